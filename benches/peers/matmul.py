#!/usr/bin/env python3
"""NumPy/BLAS peers of the matching and retrieval benches, at the same sizes.

    python benches/peers/matmul.py [--threads N] [--repeat R] [--large] [--criterion DIR]

Matching: 2,000 x 256 f32 queries against N x 256 f32 observations (N = 1k, 10k, and 100k
with --large): the matrix product alone (`Q @ D.T`, one sgemm) and the product plus the
two nearest rows per query (what the ratio test needs). Retrieval: PCA projection of a
4096-d vector onto 1024 rows, and the top 10 of N x 1024 references (f32; numpy has no
BLAS path for f16, which our kernel reads). BLAS threads are set before numpy is imported
(`--threads`, default 1, like our single-threaded kernels).

With --criterion DIR (default: $CARGO_TARGET_DIR/criterion, else target/criterion, when it
exists) our medians are read from
criterion's estimates.json files and the ratio ours/peer is printed next to each row.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path


def parse():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--large", action="store_true", help="also 100k observations (a few GB of RAM)")
    root = Path(__file__).resolve().parents[2]
    target = Path(os.environ["CARGO_TARGET_DIR"]) if os.environ.get("CARGO_TARGET_DIR") else root / "target"
    p.add_argument("--criterion", type=Path, default=target / "criterion")
    return p.parse_args()


ARGS = parse()
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ[var] = str(ARGS.threads)
import numpy as np  # noqa: E402  (after the thread variables)


def median_ms(fn, repeat):
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times))


def unit_rows(rng, rows, dim):
    x = rng.uniform(-1.0, 1.0, size=(rows, dim)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def ours_ms(group, bench, param):
    """Median of one criterion bench, in ms, or None."""
    path = ARGS.criterion / group / bench / str(param) / "new" / "estimates.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text())["median"]["point_estimate"] / 1e6


def blas_name():
    try:
        config = np.show_config(mode="dicts")
        blas = config["Build Dependencies"]["blas"]
        return f"{blas.get('name')} {blas.get('version', '')}".strip()
    except Exception:  # numpy < 1.25 has no dict mode: name the BLAS library loaded
        try:
            libs = sorted({line.split()[-1] for line in open("/proc/self/maps") if "blas" in line.lower()})
            return ", ".join(libs) or "unknown"
        except OSError:
            return "unknown"


def row(name, peer, ours):
    ratio = f"{ours / peer:8.2f}" if ours is not None else "       -"
    ours_text = f"{ours:10.2f}" if ours is not None else "         -"
    print(f"{name:44s} {peer:10.2f} {ours_text} {ratio}")


def main():
    rng = np.random.default_rng(0)
    print(f"numpy {np.__version__}, BLAS {blas_name()}, {ARGS.threads} thread(s), median of {ARGS.repeat}")
    print(f"{'peer':44s} {'peer_ms':>10s} {'ours_ms':>10s} {'ours/peer':>8s}")
    queries = unit_rows(rng, 2000, 256)
    sizes = [1_000, 10_000] + ([100_000] if ARGS.large else [])
    for n in sizes:
        db = unit_rows(rng, n, 256)
        product = median_ms(lambda: queries @ db.T, ARGS.repeat)

        def nearest_two():
            scores = queries @ db.T
            two = np.argpartition(-scores, 1, axis=1)[:, :2]
            return np.take_along_axis(scores, two, axis=1)

        top2 = median_ms(nearest_two, ARGS.repeat)
        row(f"matching 2000x256 @ {n}x256 (sgemm)", product, ours_ms("matching", "2000x256_f16", n))
        row(f"matching 2000x256 @ {n}x256 + top-2", top2, ours_ms("matching", "2000x256_f16", n))
        row(f"  (ours i8 vs the same sgemm + top-2)", top2, ours_ms("matching", "2000x256_i8", n))
        del db

    mean = rng.uniform(-0.01, 0.01, size=4096).astype(np.float32)
    basis = unit_rows(rng, 1024, 4096)
    g = unit_rows(rng, 1, 4096)[0]

    def project():
        r = basis @ (g - mean)
        return r / np.linalg.norm(r)

    row("retrieval PCA 4096 -> 1024 (sgemv)", median_ms(project, ARGS.repeat * 20),
        ours_ms("retrieval", "pca_project", "4096_to_1024"))
    for n in [1_000, 10_000, 100_000]:
        refs = unit_rows(rng, n, 1024)
        q = unit_rows(rng, 1, 1024)[0]

        def top10():
            s = refs @ q
            k = np.argpartition(-s, 10)[:10]
            return k[np.argsort(-s[k])]

        row(f"retrieval top-10 of {n}x1024 f32 (sgemv)", median_ms(top10, ARGS.repeat * 4),
            ours_ms("retrieval", "top10_f16", n))
        del refs
    return 0


if __name__ == "__main__":
    sys.exit(main())
