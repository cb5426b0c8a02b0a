#!/usr/bin/env python3
"""Prints the median of every criterion bench under a report folder, one line each.

    python3 benches/peers/summary.py [CRITERION_DIR]   (default: target/criterion)

Reads `<dir>/**/new/estimates.json` (criterion's latest run of each bench) and, when the
frame bench wrote it, `<dir>/frame_stages.md` (median ms per stage). Standard library only,
so it runs wherever the benches ran.
"""
import json
import sys
from pathlib import Path


def human(ns):
    for unit, scale in (("s", 1e9), ("ms", 1e6), ("us", 1e3)):
        if ns >= scale:
            return f"{ns / scale:.3g} {unit}"
    return f"{ns:.3g} ns"


def main():
    root = Path(__file__).resolve().parents[2]
    base = Path(sys.argv[1]) if len(sys.argv) > 1 else root / "target" / "criterion"
    if not base.is_dir():
        print(f"{base}: no criterion reports (run the benches with --bench first)", file=sys.stderr)
        return 1
    rows = []
    for estimates in sorted(base.glob("**/new/estimates.json")):
        bench_dir = estimates.parent.parent
        bench_json = estimates.parent / "benchmark.json"
        name = str(bench_dir.relative_to(base))
        if bench_json.is_file():
            name = json.loads(bench_json.read_text()).get("full_id", name)
        e = json.loads(estimates.read_text())
        median = e["median"]
        rows.append((name, median["point_estimate"], median["confidence_interval"]))
    width = max((len(r[0]) for r in rows), default=10)
    print(f"{'bench':{width}s} {'median':>10s}   95% CI of the median")
    for name, point, ci in rows:
        print(f"{name:{width}s} {human(point):>10s}   [{human(ci['lower_bound'])} .. {human(ci['upper_bound'])}]")
    stages = base / "frame_stages.md"
    if stages.is_file():
        print("\nper-stage medians (ms) of the frame bench:")
        print(stages.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
