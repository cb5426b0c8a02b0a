"""distill/gate.py: the gates a trained student must pass to replace the shipped one."""

from __future__ import annotations

import csv
import pathlib
import tempfile
import unittest

from distill import gate

HEADER = ["method", "scene", "condition", "query", "status", "inliers", "position_error_m",
          "rotation_error_deg", "features_ms", "global_ms", "covis_ms", "local_ms", "pnp_ms", "total_ms"]


def write(path: pathlib.Path, method: str, errors: dict[str, list[tuple[float, float] | None]],
          scene: str = "fountain-P11") -> None:
    """errors: per condition, one (position m, rotation deg) per query, None for a failure."""
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.writer(handle)
        if new:
            writer.writerow(HEADER)
        for condition, queries in errors.items():
            for number, error in enumerate(queries):
                status = "localized" if error else "failed"
                p, r = error if error else ("", "")
                writer.writerow([method, scene, condition, f"{number}.jpg", status, 100, p, r, 1, 0, 0, 1, 1, 3])


GOOD = (0.004, 0.1)
COARSE_ONLY = (0.3, 3.0)  # within (0.5 m, 5 deg), not (0.25 m, 2 deg)


class Gates(unittest.TestCase):
    def setUp(self) -> None:
        self.scratch = tempfile.TemporaryDirectory()
        self.root = pathlib.Path(self.scratch.name)

    def tearDown(self) -> None:
        self.scratch.cleanup()

    def judge(self, candidate, **references):
        for old in self.root.glob("*.csv"):
            old.unlink()
        path = self.root / "candidate.csv"
        write(path, "candidate", candidate)
        runs = {}
        for name, errors in references.items():
            ref = self.root / f"{name}.csv"
            write(ref, name, errors)
            runs[name] = gate.Run(str(ref))
        run = gate.Run(str(path))
        return gate.judge(run, run, runs.get("shipped"), runs.get("teachers"), runs.get("sift"))

    def test_a_student_as_good_as_the_floors_passes_and_one_query_less_fails(self):
        day = [GOOD] * 12 + [None]          # 92.3 %
        night = [GOOD] * 11 + [None] * 2    # 84.6 %
        dark = [GOOD] * 12 + [None]
        verdicts = self.judge({"day": day, "night": night, "dark": dark})
        self.assertEqual(verdicts.failed, 0, verdicts.lines)
        verdicts = self.judge({"day": [GOOD] * 11 + [COARSE_ONLY, None], "night": night, "dark": dark})
        failed = [line for line in verdicts.lines if line.startswith("FAIL")]
        self.assertEqual(len(failed), 1, verdicts.lines)
        self.assertIn("day recall at (0.25 m, 2 deg)", failed[0])
        self.assertIn("-1.0 queries of 13", failed[0])

    def test_the_day_error_is_held_to_the_shipped_students_in_the_same_run(self):
        queries = {"day": [(0.010, 0.1)] * 13, "night": [GOOD] * 13, "dark": [GOOD] * 13}
        shipped = {"day": [(0.007, 0.1)] * 13, "night": [GOOD] * 13, "dark": [GOOD] * 13}
        verdicts = self.judge(queries, shipped=shipped)
        self.assertEqual(verdicts.failed, 1, verdicts.lines)
        self.assertTrue(any(line.startswith("FAIL #13 day median") for line in verdicts.lines))

    def test_every_threshold_of_every_condition_is_held_to_the_teachers_less_three_points(self):
        mine = {"day": [GOOD] * 13, "night": [GOOD] * 13, "dark": [GOOD] * 12 + [COARSE_ONLY]}
        teachers = {"day": [GOOD] * 13, "night": [GOOD] * 13, "dark": [GOOD] * 13}
        verdicts = self.judge(mine, teachers=teachers)
        failed = [line for line in verdicts.lines if line.startswith("FAIL")]
        # (0.25 m, 2 deg) and the finer (0.05 m, 0.5 deg) lose a query: 7.7 points, over 3.
        self.assertEqual(len(failed), 2, verdicts.lines)
        self.assertTrue(all("#15 dark" in line for line in failed))

    def test_a_file_of_several_methods_needs_one_named(self):
        path = self.root / "both.csv"
        write(path, "a", {"day": [GOOD]})
        write(path, "b", {"day": [None]})
        with self.assertRaisesRegex(gate.GateError, "2 methods"):
            gate.Run(str(path))
        self.assertEqual(gate.recall(gate.Run(f"{path}:b").select("day"), gate.FINE), 0.0)


if __name__ == "__main__":
    unittest.main()
