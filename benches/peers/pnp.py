#!/usr/bin/env python3
"""OpenCV's solvePnPRansac against our P3P-RANSAC + refinement, on identical correspondences.

    python benches/peers/pnp.py [--repeat R] [--ours target/debug/examples/pnp_peer]

Runs our `pnp_peer` example, which writes 1,000 synthetic 2D-3D correspondences at 30% and
70% outliers (the `pnp` bench's scenes) and prints its own median time per file, then
times OpenCV on the same files with the same settings: P3P minimal solver, 12 px, confidence
0.9999, at most 10,000 iterations, then Levenberg-Marquardt on the inliers
(solvePnPRefineLM), single-threaded. OpenCV's USAC variant (cv2.USAC_DEFAULT) is timed too
when this OpenCV has it. Needs numpy and opencv-python-headless.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import cv2


def load(path):
    lines = Path(path).read_text().splitlines()
    cam = lines[0].split()
    width, height = int(cam[2]), int(cam[3])
    fx, fy, cx, cy = map(float, cam[4:8])
    truth = np.array(list(map(float, lines[1].split()[1:])))
    data = np.loadtxt(lines[2:], dtype=np.float64)
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    # Both libraries project with u = fx x/z + cx on the same K, so the synthetic pixels
    # mean the same geometry to both (the COLMAP/OpenCV half-pixel difference only matters
    # when converting a calibration from one convention to the other).
    image = np.ascontiguousarray(data[:, 0:2])
    world = np.ascontiguousarray(data[:, 2:5])
    return k, image, world, data[:, 5].astype(bool), truth, (width, height)


def quat_to_rot(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def errors(rvec, tvec, truth):
    r_est, _ = cv2.Rodrigues(rvec)
    r_gt = quat_to_rot(truth[:4])
    t_gt = truth[4:7]
    c_est = -r_est.T @ tvec.ravel()
    c_gt = -r_gt.T @ t_gt
    cos = np.clip((np.trace(r_est.T @ r_gt) - 1) / 2, -1, 1)
    return float(np.linalg.norm(c_est - c_gt)), float(np.degrees(np.arccos(cos)))


def solve(k, image, world, usac):
    if usac:
        params = cv2.UsacParams()
        params.sampler = cv2.SAMPLING_UNIFORM
        params.threshold = 12.0
        params.confidence = 0.9999
        params.maxIterations = 10000
        params.loMethod = cv2.LOCAL_OPTIM_INNER_LO
        params.score = cv2.SCORE_METHOD_MSAC
        ok, _k, rvec, tvec, inliers = cv2.solvePnPRansac(world, image, k, None, params=params)
    else:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            world, image, k, None, iterationsCount=10000, reprojectionError=12.0,
            confidence=0.9999, flags=cv2.SOLVEPNP_P3P)
    if not ok or inliers is None:
        return None
    idx = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(world[idx], image[idx], k, None, rvec, tvec)
    return rvec, tvec, len(idx)


def time_peer(k, image, world, usac, repeat):
    solve(k, image, world, usac)
    times, result = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        result = solve(k, image, world, usac)
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times)), result


def main():
    root = Path(__file__).resolve().parents[2]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=50)
    p.add_argument("--ours", type=Path, default=root / "target" / "debug" / "examples" / "pnp_peer")
    p.add_argument("--out", type=Path, help="where the correspondence files go (default: a temporary folder)")
    args = p.parse_args()
    cv2.setNumThreads(1)
    if not args.ours.is_file():
        print(f"{args.ours} is missing: run `cargo build --workspace --all-targets` first", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="hfloc-pnp-"))
    ours = subprocess.run([str(args.ours), str(out), str(args.repeat)], check=True, capture_output=True, text=True).stdout
    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}, 1 thread, median of {args.repeat}")
    print(f"{'case':26s} {'solver':22s} {'ms':>8s} {'inliers':>8s} {'pos_err_m':>10s} {'rot_err_deg':>11s} {'ours/peer':>9s}")
    variants = [("opencv P3P RANSAC+LM", False)]
    if hasattr(cv2, "UsacParams"):
        variants.append(("opencv USAC+LM", True))
    for line in ours.splitlines():
        path, our_ms, our_inliers, _iterations, our_pos, our_rot = line.split()
        our_ms = float(our_ms)
        case = f"{Path(path).stem} (1000 corr.)"
        print(f"{case:26s} {'hfloc P3P-RANSAC+LM':22s} {our_ms:8.2f} {our_inliers:>8s} {float(our_pos):10.4f} {float(our_rot):11.4f} {'':>9s}")
        k, image, world, _inlier, truth, _size = load(path)
        for name, usac in variants:
            peer_ms, result = time_peer(k, image, world, usac, args.repeat)
            if result is None:
                print(f"{case:26s} {name:22s} {peer_ms:8.2f} {'failed':>8s}")
                continue
            rvec, tvec, n = result
            pos, rot = errors(rvec, tvec, truth)
            print(f"{case:26s} {name:22s} {peer_ms:8.2f} {n:8d} {pos:10.4f} {rot:11.4f} {our_ms / peer_ms:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
