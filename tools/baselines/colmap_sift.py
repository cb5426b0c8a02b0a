#!/usr/bin/env python3
"""Structure-based baseline with COLMAP SIFT (pycolmap 3.11), for `hfmap eval --baseline`.

Per scene: SIFT on the references, exhaustive matching with geometric verification,
triangulation with the ground-truth reference poses fixed (COLMAP's point triangulator); then
per query: SIFT, mutual-nearest-neighbour + ratio matching to every reference, 2D-3D through
the references' triangulated keypoints, and pycolmap's absolute pose estimation (P3P RANSAC)
with refinement. Writes `results.csv` with the columns of `hfmap eval` (method `colmap-sift`):
features = query SIFT, local = 2D-3D matching, pnp = pose estimation; there is no retrieval or
covisibility stage (global and covis are 0).

`--conditions night,dark` degrade the queries with `hfmap degrade` (the default parameters of
`hfmap eval`), so SIFT sees the very same pixels as hfloc: one implementation of each condition,
its noise seeded by the query's name, JPEG included.

Usage: colmap_sift.py --dataset <scene or parent> [...] [--conditions day,night,dark]
                      [--hfmap target/debug/hfmap] --out results.csv
Requires: pycolmap==3.11.1 (numpy 1.x compatible), numpy, Pillow; the hfmap binary for night
and dark.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image

HEADER = ("method,scene,condition,query,status,inliers,position_error_m,rotation_error_deg,"
          "features_ms,global_ms,covis_ms,local_ms,pnp_ms,total_ms")


def find_scenes(roots):
    def is_scene(d):
        return (d / "queries.txt").is_file() and (d / "images.txt").is_file()
    scenes = []
    for root in map(Path, roots):
        if is_scene(root):
            scenes.append(root)
            continue
        found = [d for d in sorted(root.glob("*")) if is_scene(d)]
        found += [d for d in sorted(root.glob("*/*")) if is_scene(d)]
        if not found:
            sys.exit(f"{root}: holds no scene (images.txt + queries.txt) up to two levels down")
        scenes += sorted(found)
    return scenes


def read_list(path):
    return [l.strip() for l in path.read_text().splitlines() if l.strip() and not l.startswith("#")]


def read_cameras(path):
    cams = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        f = line.split()
        cams[int(f[0])] = (f[1], int(f[2]), int(f[3]), [float(v) for v in f[4:]])
    return cams


def read_poses(path):
    """name -> (camera_id, qvec wxyz, tvec), world-to-camera."""
    poses = {}
    lines = [l for l in path.read_text().splitlines() if not l.startswith("#")]
    for line in lines:
        f = line.split()
        if len(f) >= 10 and f[0].isdigit():
            poses[f[9]] = (int(f[8]), np.array([float(v) for v in f[1:5]]), np.array([float(v) for v in f[5:8]]))
    return poses


def rotmat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def errors(r_est, t_est, r_gt, t_gt):
    c_est, c_gt = -r_est.T @ t_est, -r_gt.T @ t_gt
    cos = np.clip((np.trace(r_est @ r_gt.T) - 1) / 2, -1.0, 1.0)
    return float(np.linalg.norm(c_est - c_gt)), float(np.degrees(np.arccos(cos)))


CONDITIONS = ("day", "night", "dark")


def query_pixels(hfmap, image, name, condition, work):
    """The query's 8-bit gray pixels under `condition`: as recorded by day, else exactly what
    `hfmap eval` localizes (written losslessly by `hfmap degrade`)."""
    if condition == "day":
        return np.asarray(Image.open(image).convert("L"))
    out = work / f"degraded-{condition}.png"
    subprocess.run([hfmap, "degrade", "--condition", condition, "--name", name, "--in", str(image),
                    "--out", str(out)], check=True)
    return np.asarray(Image.open(out).convert("L"))


def unit_rows(d):
    d = d.astype(np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def mutual_ratio_matches(q, r, ratio=0.8):
    """Query->reference index pairs: mutual nearest neighbours passing Lowe's ratio test."""
    if len(q) < 2 or len(r) < 2:
        return np.zeros((0, 2), dtype=int)
    sim = q @ r.T
    rows = np.arange(len(q))
    top2 = np.argpartition(-sim, 1, axis=1)[:, :2]
    swap = sim[rows, top2[:, 1]] > sim[rows, top2[:, 0]]
    top2[swap] = top2[swap][:, ::-1]
    dist = lambda s: np.sqrt(np.maximum(2 - 2 * s, 0))
    best, second = dist(sim[rows, top2[:, 0]]), dist(sim[rows, top2[:, 1]])
    back = np.argmax(sim, axis=0)
    keep = (best < ratio * second) & (back[top2[:, 0]] == rows)
    return np.stack([np.nonzero(keep)[0], top2[keep, 0]], axis=1)


def build_reference_model(scene, work, refs, cams, poses, sift_options):
    db_path = work / "database.db"
    model, w, h, params = cams[poses[refs[0]][0]]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(str(p) for p in params)
    pycolmap.extract_features(db_path, scene / "images", image_list=refs, camera_mode=pycolmap.CameraMode.SINGLE,
                              camera_model=model, reader_options=reader, sift_options=sift_options,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db_path, device=pycolmap.Device.cpu)
    db = pycolmap.Database(str(db_path))
    rec = pycolmap.Reconstruction()
    for camera in db.read_all_cameras():
        rec.add_camera(camera)
    ids = {}
    for image in db.read_all_images():
        _, q, t = poses[image.name]
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), t)
        keypoints = db.read_keypoints(image.image_id)[:, :2].astype(np.float64)
        rec.add_image(pycolmap.Image(name=image.name, keypoints=keypoints, cam_from_world=rigid,
                                     camera_id=image.camera_id, id=image.image_id))
        rec.register_image(image.image_id)
        ids[image.name] = image.image_id
    descriptors = {i: unit_rows(db.read_descriptors(i)) for i in ids.values()}
    db.close()
    out = work / "triangulated"
    out.mkdir()
    rec = pycolmap.triangulate_points(rec, db_path, scene / "images", out)
    return rec, ids, descriptors


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", action="append", required=True)
    ap.add_argument("--conditions", default="day")
    ap.add_argument("--max-features", type=int, default=4096)
    ap.add_argument("--ransac-threshold", type=float, default=12.0)
    ap.add_argument("--min-inliers", type=int, default=12)
    ap.add_argument("--hfmap", default=str(Path(os.environ.get("CARGO_TARGET_DIR", "target")) / "debug" / "hfmap"),
                    help="hfmap binary that degrades the night and dark queries")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    conditions = [c for c in args.conditions.split(",") if c]
    if any(c not in CONDITIONS for c in conditions):
        sys.exit(f"--conditions {args.conditions!r}: only {', '.join(CONDITIONS)} are known")
    if any(c != "day" for c in conditions) and not Path(args.hfmap).is_file():
        sys.exit(f"--hfmap {args.hfmap}: not found; night and dark need it (cargo build --workspace)")

    sift_options = pycolmap.SiftExtractionOptions()
    sift_options.max_num_features = args.max_features
    sift = pycolmap.Sift(sift_options, pycolmap.Device.cpu)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = args.ransac_threshold
    rows = [HEADER]
    for scene in find_scenes(args.dataset):
        refs, queries = read_list(scene / "references.txt"), read_list(scene / "queries.txt")
        cams, poses = read_cameras(scene / "cameras.txt"), read_poses(scene / "images.txt")
        work = Path(tempfile.mkdtemp(prefix="colmap-sift-"))
        try:
            t0 = time.perf_counter()
            rec, ids, descriptors = build_reference_model(scene, work, refs, cams, poses, sift_options)
            print(f"{scene.name}: {rec.num_points3D()} points from {len(refs)} references "
                  f"in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            # Keypoint index -> 3D point id, from the tracks (the triangulated model's images may
            # come back without their points2D).
            point_of = {i: np.full(len(descriptors[i]), -1, dtype=np.int64) for i in ids.values()}
            for pid, point in rec.points3D.items():
                for element in point.track.elements:
                    if element.image_id in point_of:
                        point_of[element.image_id][element.point2D_idx] = pid
            xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
            for condition in conditions:
                for name in queries:
                    cam_id, q_gt, t_gt = poses[name]
                    model, w, h, params = cams[cam_id]
                    camera = pycolmap.Camera(model=model, width=w, height=h, params=params)
                    gray = query_pixels(args.hfmap, scene / "images" / name, name, condition, work)
                    t = time.perf_counter()
                    keypoints, desc = sift.extract(np.ascontiguousarray(gray))
                    features_ms = 1e3 * (time.perf_counter() - t)
                    t = time.perf_counter()
                    desc = unit_rows(desc)
                    pairs = {}
                    for image_id, ref_desc in descriptors.items():
                        for qi, ri in mutual_ratio_matches(desc, ref_desc):
                            pid = point_of[image_id][ri]
                            if pid >= 0 and qi not in pairs:
                                pairs[qi] = pid
                    local_ms = 1e3 * (time.perf_counter() - t)
                    t = time.perf_counter()
                    result = None
                    if len(pairs) >= 4:
                        p2d = np.array([keypoints[qi, :2] for qi in pairs], dtype=np.float64)
                        p3d = np.array([xyz[pid] for pid in pairs.values()], dtype=np.float64)
                        result = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera, est)
                    pnp_ms = 1e3 * (time.perf_counter() - t)
                    inliers = int(result["num_inliers"]) if result else 0
                    status, pos, rot = "failed", "", ""
                    if result and inliers >= args.min_inliers:
                        pose = result["cam_from_world"]
                        p, r = errors(pose.rotation.matrix(), np.asarray(pose.translation), rotmat(q_gt), t_gt)
                        status, pos, rot = "localized", repr(p), repr(r)
                    else:
                        inliers = 0
                    total = features_ms + local_ms + pnp_ms
                    rows.append(f"colmap-sift,{scene.name},{condition},{name},{status},{inliers},{pos},{rot},"
                                f"{features_ms},0,0,{local_ms},{pnp_ms},{total}")
                    print(f"{scene.name}/{name} ({condition}): {status}, {inliers} inliers of {len(pairs)} "
                          f"2D-3D matches, error {pos or '-'} m / {rot or '-'} deg", file=sys.stderr)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(rows) + "\n")
    print(f"wrote {args.out} ({len(rows) - 1} queries)", file=sys.stderr)


if __name__ == "__main__":
    main()
