"""Folds `hfmap eval` results.csv files into the operating-point table of BENCHMARKS.md.

    python3 tools/operating_points.py build/operating-points/*/results.csv

One row per method: recall at (0.25 m, 2 deg) and (0.5 m, 5 deg) by day and at night, the median
position error of the localized day queries, and the median milliseconds per stage over the day
queries (features, local matching, PnP, total). Stdlib only.
"""

from __future__ import annotations

import csv
import statistics
import sys
from pathlib import Path

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0))
STAGES = ("features_ms", "local_ms", "pnp_ms", "total_ms")


def recall(rows: list[dict[str, str]], metres: float, degrees: float) -> float:
    hits = sum(
        1
        for r in rows
        if r["status"] == "localized"
        and float(r["position_error_m"]) <= metres
        and float(r["rotation_error_deg"]) <= degrees
    )
    return 100.0 * hits / len(rows) if rows else 0.0


def median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def table(paths: list[Path]) -> str:
    lines = [
        "| point | day recall (0.25 m, 2°) / (0.5 m, 5°) | night | median error day (mm) "
        "| features ms | matching ms | PnP ms | total ms |",
        "|---|---|---|---|---:|---:|---:|---:|",
    ]
    for path in paths:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        for method in dict.fromkeys(r["method"] for r in rows):
            mine = [r for r in rows if r["method"] == method]
            day = [r for r in mine if r["condition"] == "day"]
            night = [r for r in mine if r["condition"] == "night"]
            day_recall = " / ".join(f"{recall(day, m, d):.1f}" for m, d in THRESHOLDS)
            night_recall = " / ".join(f"{recall(night, m, d):.1f}" for m, d in THRESHOLDS)
            error_mm = 1e3 * median(
                [float(r["position_error_m"]) for r in day if r["status"] == "localized"]
            )
            stages = " | ".join(f"{median([float(r[s]) for r in day]):.1f}" for s in STAGES)
            lines.append(f"| {method} | {day_recall} | {night_recall} | {error_mm:.1f} | {stages} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    missing = [p for p in argv if not Path(p).is_file()]
    if missing:
        print(f"operating_points.py: no such results file: {', '.join(missing)}", file=sys.stderr)
        return 1
    try:
        print(table([Path(p) for p in argv]))
    except (KeyError, ValueError) as error:
        print(f"operating_points.py: malformed results.csv: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
