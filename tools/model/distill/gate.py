"""Whether a trained student may replace the shipped one: issue #13's accuracy floor and #15's gates.

    python3 tools/model/distill/gate.py --candidate C.csv [--device-model D.csv] [--shipped S.csv]
                                        [--teachers T.csv] [--sift F.csv]

Every file is an `hfmap eval` results.csv (tools/baselines/colmap_sift.py writes the same
columns) over the same queries and conditions; a file holding several methods takes
``FILE:METHOD``. Recall is hfmap's own (tools/hfmap/src/eval/scoring.rs): the share of all
queries of a condition localized within both errors of a building-scale threshold, inclusive; the
median position error is over the localized ones. The gates:

* #13, item 1: by day recall at (0.25 m, 2 deg) and (0.5 m, 5 deg) at least 92.3, at night at
  least 84.6, and the day median position error at most 1.25x the shipped student's (5.0 mm
  when no --shipped run is given);
* #15, item 2 (with --teachers): within 3 points of the teachers at every threshold, every
  condition;
* #15, item 3: in the dark, recall at (0.25 m, 2 deg) at least 90 with the device model
  (--device-model, else the candidate);
* #15, item 4 (with --sift): the Strecha scenes' day median position error at most 1.2x
  COLMAP SIFT's.

Prints the recall table and one line per gate, PASS or FAIL with its margin in queries; exits 0
when every gate it could judge passed, 1 otherwise. Stdlib only.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

THRESHOLDS = ((0.05, 0.5), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
FINE, COARSE = THRESHOLDS[1], THRESHOLDS[2]
STRECHA = ("fountain-P11", "Herz-Jesus-P8")
DAY_FLOOR, NIGHT_FLOOR = 92.3, 84.6
DAY_ERROR_FACTOR = 1.25
SHIPPED_DAY_MEDIAN_M = 0.0050
TEACHER_GAP = 3.0
DARK_FLOOR = 90.0
SIFT_ERROR_FACTOR = 1.2
#: Recall is printed to one decimal; a floor taken from such a figure allows its rounding.
ROUNDING = 0.05


class GateError(ValueError):
    """A results file cannot be judged; the message names it."""


class Run:
    """One method's rows of one results.csv."""

    def __init__(self, spec: str) -> None:
        path, _, method = spec.partition(":") if not Path(spec).is_file() else (spec, "", "")
        self.path = Path(path)
        if not self.path.is_file():
            raise GateError(f"no such results file: {self.path}")
        try:
            with self.path.open(newline="") as handle:
                rows = list(csv.DictReader(handle))
        except (OSError, csv.Error) as error:
            raise GateError(f"{self.path}: unreadable: {error}") from error
        methods = list(dict.fromkeys(r.get("method", "") for r in rows))
        if not method:
            if len(methods) != 1:
                raise GateError(f"{self.path} holds {len(methods)} methods ({', '.join(methods)}): "
                                "name one as FILE:METHOD")
            method = methods[0]
        self.method = method
        self.rows = [r for r in rows if r.get("method") == method]
        if not self.rows:
            raise GateError(f"{self.path} has no rows of method {method!r} (it has {', '.join(methods)})")
        for number, row in enumerate(self.rows, start=2):
            for column in ("scene", "condition", "status", "position_error_m", "rotation_error_deg"):
                if column not in row:
                    raise GateError(f"{self.path}: line {number} lacks the column {column}")

    def select(self, condition: str, scenes: tuple[str, ...] | None = None) -> list[dict[str, str]]:
        return [r for r in self.rows if r["condition"] == condition
                and (scenes is None or r["scene"] in scenes)]

    def conditions(self) -> list[str]:
        return list(dict.fromkeys(r["condition"] for r in self.rows))


def errors(row: dict[str, str]) -> tuple[float, float] | None:
    if row["status"] != "localized":
        return None
    try:
        return float(row["position_error_m"]), float(row["rotation_error_deg"])
    except ValueError:
        return None


def recall(rows: list[dict[str, str]], threshold: tuple[float, float]) -> float:
    if not rows:
        return 0.0
    hits = 0
    for row in rows:
        e = errors(row)
        hits += e is not None and e[0] <= threshold[0] and e[1] <= threshold[1]
    return 100.0 * hits / len(rows)


def median_position(rows: list[dict[str, str]]) -> float | None:
    values = [e[0] for e in map(errors, rows) if e is not None]
    return statistics.median(values) if values else None


def query_points(rows: list[dict[str, str]]) -> float:
    return 100.0 / len(rows) if rows else float("nan")


class Verdicts:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.failed = 0

    def floor(self, name: str, value: float, floor: float, rows: list[dict[str, str]]) -> None:
        passed = value + ROUNDING >= floor
        self.failed += not passed
        margin = (value - floor) / query_points(rows)
        self.lines.append(f"{'PASS' if passed else 'FAIL'} {name}: {value:.1f} against {floor:.1f} "
                          f"({margin:+.1f} queries of {len(rows)})")

    def ceiling(self, name: str, value: float | None, ceiling: float | None) -> None:
        if value is None or ceiling is None:
            self.failed += 1
            self.lines.append(f"FAIL {name}: no localized query to take a median of")
            return
        passed = value <= ceiling
        self.failed += not passed
        self.lines.append(f"{'PASS' if passed else 'FAIL'} {name}: {1e3 * value:.1f} mm against at most "
                          f"{1e3 * ceiling:.1f} mm")


def judge(candidate: Run, device: Run, shipped: Run | None, teachers: Run | None,
          sift: Run | None) -> Verdicts:
    verdicts = Verdicts()
    for condition, floor in (("day", DAY_FLOOR), ("night", NIGHT_FLOOR)):
        rows = candidate.select(condition)
        if not rows:
            raise GateError(f"{candidate.path} has no {condition} queries")
        for threshold in (FINE, COARSE):
            verdicts.floor(f"#13 {condition} recall at ({threshold[0]} m, {threshold[1]:g} deg)",
                           recall(rows, threshold), floor, rows)
    reference = median_position(shipped.select("day")) if shipped else SHIPPED_DAY_MEDIAN_M
    verdicts.ceiling("#13 day median position error, 1.25x the shipped student's",
                     median_position(candidate.select("day")),
                     None if reference is None else DAY_ERROR_FACTOR * reference)
    if teachers is not None:
        for condition in candidate.conditions():
            theirs = teachers.select(condition)
            if not theirs:
                verdicts.failed += 1
                verdicts.lines.append(f"FAIL #15 teachers' gap, {condition}: {teachers.path} has no such queries")
                continue
            mine = candidate.select(condition)
            for threshold in THRESHOLDS:
                verdicts.floor(f"#15 {condition} recall at ({threshold[0]} m, {threshold[1]:g} deg), "
                               "teachers' less 3", recall(mine, threshold),
                               recall(theirs, threshold) - TEACHER_GAP, mine)
    dark = device.select("dark")
    if dark:
        verdicts.floor(f"#15 dark recall at (0.25 m, 2 deg), {device.method}", recall(dark, FINE),
                       DARK_FLOOR, dark)
    else:
        verdicts.failed += 1
        verdicts.lines.append(f"FAIL #15 dark recall: {device.path} has no dark queries")
    if sift is not None:
        theirs = median_position(sift.select("day", STRECHA))
        verdicts.ceiling("#15 Strecha day median position error, 1.2x COLMAP SIFT's",
                         median_position(candidate.select("day", STRECHA)),
                         None if theirs is None else SIFT_ERROR_FACTOR * theirs)
    return verdicts


def table(runs: dict[str, Run | None]) -> str:
    lines = ["| role | method | condition | recall (0.05 m, 0.5°) / (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°) "
             "| median position error |", "|---|---|---|---|---:|"]
    shown = set()
    for role, run in runs.items():
        if run is None or (run.path.resolve(), run.method) in shown:
            continue
        shown.add((run.path.resolve(), run.method))
        for condition in run.conditions():
            rows = run.select(condition)
            cells = " / ".join(f"{recall(rows, t):.1f}" for t in THRESHOLDS)
            middle = median_position(rows)
            error = "—" if middle is None else f"{1e3 * middle:.1f} mm"
            lines.append(f"| {role} | {run.method} | {condition} | {cells} | {error} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--candidate", required=True, help="the student's fp32 results")
    parser.add_argument("--device-model", help="the model the devices would run (int8), if not the candidate")
    parser.add_argument("--shipped", help="the shipped student, run beside the candidate")
    parser.add_argument("--teachers", help="the two-network teachers (tools/eval_all.sh)")
    parser.add_argument("--sift", help="COLMAP SIFT (tools/baselines/colmap_sift.py)")
    args = parser.parse_args(argv)
    try:
        candidate = Run(args.candidate)
        device = Run(args.device_model) if args.device_model else candidate
        shipped, teachers, sift = (Run(s) if s else None for s in (args.shipped, args.teachers, args.sift))
        runs = {"candidate": candidate, "device model": device, "shipped": shipped,
                "teachers": teachers, "COLMAP SIFT": sift}
        verdicts = judge(candidate, device, shipped, teachers, sift)
    except GateError as error:
        print(f"gate.py: error: {error}", file=sys.stderr)
        return 2
    print(table(runs))
    print()
    print("\n".join(verdicts.lines))
    print(f"\n{'every gate passed' if not verdicts.failed else f'{verdicts.failed} gate(s) failed'}")
    return 0 if not verdicts.failed else 1


if __name__ == "__main__":
    sys.exit(main())
