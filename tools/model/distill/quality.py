"""Quality of a student against its teachers on the evaluation scenes, with ground-truth poses.

Per model (DISK teacher, HF-Net fp32, HF-Net int8), on consecutive reference pairs at 480x640 with
the runtime's detector (NMS radius 4, 2,000 keypoints, 4 px border):

* **repeatability**: a keypoint of view A, moved into view B with its depth, is repeated when B has
  a keypoint within 3 px. The datasets carry no depth maps, so depth comes from the pair itself:
  DISK mutual matches that agree with the ground-truth epipolar geometry to 1 px are triangulated
  with the ground-truth poses, and a keypoint takes the median depth of the support points within
  12 px when at least 3 lie there and they agree to 10 % (so depth edges are skipped). Only
  keypoints with such support and landing inside B count. The same support serves every model;
  it sits on DISK's keypoints, which may favour the teacher slightly.
* **matching score**: mutual nearest-neighbour descriptor matches within 2 px of the ground-truth
  epipolar line, divided by the mean keypoint count of the two views; **precision**: their share
  of all mutual matches.

Global descriptors: recall@1/@5 of the right scene and of a covisible reference over the four
scenes (teachers.evaluate's protocol) and leave-one-out recall on the held-out landmark proxy.

Usage: python -m distill.quality --fp32 models/hfnet-fp32.onnx --int8 models/hfnet-int8.onnx
       [--out build/eval/quality.json]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from teachers import evaluate  # noqa: E402
from teachers.common import OUTPUT_DIR, View, fundamental_matrix, load_gray, sampson_distance  # noqa: E402

HEIGHT, WIDTH = 480, 640
BORDER = 4
THRESHOLD = 0.005
REPEAT_PX = 3.0
SUPPORT_RADIUS_PX = 12.0
SUPPORT_MIN = 3
SUPPORT_DEPTH_SPREAD = 1.10
SUPPORT_EPIPOLAR_PX = 1.0


def session(path: pathlib.Path):
    import onnxruntime as ort

    if not path.is_file():
        raise SystemExit(f"distill.quality: error: model {path} is missing")
    options = ort.SessionOptions()
    options.intra_op_num_threads = os.cpu_count() or 2
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def dense_scores(logits: np.ndarray) -> np.ndarray:
    """[65, h, w] cell logits -> [8h, 8w] scores: softmax, dustbin dropped, depth-to-space."""
    prob = np.exp(logits - logits.max(axis=0, keepdims=True))
    prob /= prob.sum(axis=0, keepdims=True)
    _, h, w = prob.shape
    return prob[:64].reshape(8, 8, h, w).transpose(2, 0, 3, 1).reshape(h * 8, w * 8)


def bilinear(descriptors: np.ndarray, keypoints: np.ndarray, stride: int) -> np.ndarray:
    """Samples [D, h, w] at pixel indices (x, y) as the runtime does (cell centres at 8i + 3.5)."""
    dim, h, w = descriptors.shape
    fx = np.clip((keypoints[:, 0] + 0.5) / stride - 0.5, 0, w - 1)
    fy = np.clip((keypoints[:, 1] + 0.5) / stride - 0.5, 0, h - 1)
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = fx - x0, fy - y0
    out = (descriptors[:, y0, x0] * (1 - ax) * (1 - ay) + descriptors[:, y0, x1] * ax * (1 - ay)
           + descriptors[:, y1, x0] * (1 - ax) * ay + descriptors[:, y1, x1] * ax * ay).T
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def features(model, view: View) -> tuple[np.ndarray, np.ndarray]:
    image = load_gray(view.path, HEIGHT, WIDTH)[None, None]
    scores, descriptors = model.run(["keypoint_scores", "local_descriptors"], {"image": image})
    dense = scores[0, 0] if scores.shape[1] == 1 else dense_scores(scores[0])
    dense = dense.copy()
    dense[:BORDER], dense[-BORDER:], dense[:, :BORDER], dense[:, -BORDER:] = 0, 0, 0, 0
    dense[dense < THRESHOLD] = 0
    keypoints = evaluate.detect(dense)
    keypoints = keypoints[dense[keypoints[:, 1], keypoints[:, 0]] > 0]
    stride = HEIGHT // descriptors.shape[2]
    return keypoints, bilinear(descriptors[0], keypoints, stride)


def projection(view: View) -> np.ndarray:
    k = view.camera.scaled_matrix(HEIGHT, WIDTH)
    return k @ np.concatenate([view.rotation, view.translation[:, None]], axis=1)


def triangulate(p1: np.ndarray, p2: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of [N, 2] pixel pairs -> [N, 3] world points."""
    rows = np.stack([x1[:, :1] * p1[2] - p1[0], x1[:, 1:] * p1[2] - p1[1],
                     x2[:, :1] * p2[2] - p2[0], x2[:, 1:] * p2[2] - p2[1]], axis=1)
    _, _, vt = np.linalg.svd(rows)
    homogeneous = vt[:, -1]
    return homogeneous[:, :3] / homogeneous[:, 3:]


def project(p: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ p.T
    return h[:, :2] / h[:, 2:], h[:, 2]


def support_points(teacher, a: View, b: View) -> np.ndarray:
    """World points from DISK matches that fit the ground-truth geometry to 1 px in both views."""
    kp1, d1 = features(teacher, a)
    kp2, d2 = features(teacher, b)
    matches = evaluate.mutual_nearest_neighbours(d1, d2)
    x1 = kp1[matches[:, 0]] + 0.5
    x2 = kp2[matches[:, 1]] + 0.5
    f = fundamental_matrix(a, b, a.camera.scaled_matrix(HEIGHT, WIDTH), b.camera.scaled_matrix(HEIGHT, WIDTH))
    good = sampson_distance(f, x1, x2) < SUPPORT_EPIPOLAR_PX
    points = triangulate(projection(a), projection(b), x1[good], x2[good])
    keep = np.ones(len(points), dtype=bool)
    for view, x in ((a, x1[good]), (b, x2[good])):
        reprojected, depth = project(projection(view), points)
        keep &= (depth > 0) & (np.linalg.norm(reprojected - x, axis=1) < SUPPORT_EPIPOLAR_PX)
    return points[keep]


def transfer(view_from: View, view_to: View, keypoints: np.ndarray, support: np.ndarray):
    """Moves keypoints (pixel indices) of view_from into view_to; NaN where depth is unknown."""
    p_from = projection(view_from)
    support_px, support_depth = project(p_from, support)
    x = keypoints + 0.5
    distance = np.linalg.norm(x[:, None, :] - support_px[None, :, :], axis=2)
    out = np.full((len(x), 2), np.nan)
    k_inv = np.linalg.inv(view_from.camera.scaled_matrix(HEIGHT, WIDTH))
    for i in range(len(x)):
        near = support_depth[distance[i] < SUPPORT_RADIUS_PX]
        if len(near) < SUPPORT_MIN or near.max() > SUPPORT_DEPTH_SPREAD * near.min():
            continue
        ray = k_inv @ np.array([x[i, 0], x[i, 1], 1.0])
        camera_point = ray * np.median(near)
        world = view_from.rotation.T @ (camera_point - view_from.translation)
        moved, depth = project(projection(view_to), world[None])
        if depth[0] > 0 and 0 <= moved[0, 0] < WIDTH and 0 <= moved[0, 1] < HEIGHT:
            out[i] = moved[0]
    return out


def pair_metrics(model, a: View, b: View, support: np.ndarray) -> dict:
    kp1, d1 = features(model, a)
    kp2, d2 = features(model, b)
    repeated, visible = 0, 0
    for (va, vb, ka, kb) in ((a, b, kp1, kp2), (b, a, kp2, kp1)):
        moved = transfer(va, vb, ka, support)
        known = ~np.isnan(moved[:, 0])
        visible += int(known.sum())
        if known.any():
            nearest = np.linalg.norm(moved[known][:, None, :] - (kb[None, :, :] + 0.5), axis=2).min(axis=1)
            repeated += int((nearest < REPEAT_PX).sum())
    matches = evaluate.mutual_nearest_neighbours(d1, d2)
    f = fundamental_matrix(a, b, a.camera.scaled_matrix(HEIGHT, WIDTH), b.camera.scaled_matrix(HEIGHT, WIDTH))
    error = sampson_distance(f, kp1[matches[:, 0]] + 0.5, kp2[matches[:, 1]] + 0.5)
    correct = int((error < evaluate.INLIER_PX).sum())
    return {"keypoints": (len(kp1) + len(kp2)) / 2, "repeated": repeated, "visible": visible,
            "matches": int(len(matches)), "correct": correct}


def global_metrics(model) -> dict:
    data = evaluate.retrieval_set()
    queries = evaluate.global_descriptors(model, data.queries, HEIGHT, WIDTH)
    references = evaluate.global_descriptors(model, data.references, HEIGHT, WIDTH)
    result = evaluate.retrieval_metrics(data, queries, references)
    groups = evaluate.validation_groups()
    descriptors = {}
    for members in groups.values():
        for path in members:
            image = load_gray(path, HEIGHT, WIDTH)[None, None]
            descriptors[path] = model.run(["global_descriptor"], {"image": image})[0][0]
    result.update(evaluate.validation_metrics(descriptors, groups))
    return {k: float(v) for k, v in result.items() if not isinstance(v, list)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fp32", type=pathlib.Path, required=True)
    parser.add_argument("--int8", type=pathlib.Path)
    parser.add_argument("--disk", type=pathlib.Path, default=OUTPUT_DIR / "disk-480x640.onnx")
    parser.add_argument("--global-teacher", type=pathlib.Path, default=OUTPUT_DIR / "global-480x640.onnx")
    parser.add_argument("--pairs-per-scene", type=int, default=3)
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)
    teacher = session(args.disk)
    models = {"teachers (DISK + GeM)": (teacher, session(args.global_teacher)),
              "HF-Net fp32": (session(args.fp32),) * 2}
    if args.int8:
        models["HF-Net int8"] = (session(args.int8),) * 2
    pairs = evaluate.disk_pairs(args.pairs_per_scene)
    supports = [support_points(teacher, a, b) for a, b in pairs]
    report = {}
    for name, (local_model, global_model) in models.items():
        totals = {"keypoints": 0.0, "repeated": 0, "visible": 0, "matches": 0, "correct": 0}
        for (a, b), support in zip(pairs, supports):
            for key, value in pair_metrics(local_model, a, b, support).items():
                totals[key] += value
        report[name] = {
            "pairs": len(pairs),
            "repeatability": totals["repeated"] / max(totals["visible"], 1),
            "keypoints_with_depth": totals["visible"] / (2 * max(totals["keypoints"], 1)),
            "matching_score": totals["correct"] / max(totals["keypoints"], 1),
            "precision": totals["correct"] / max(totals["matches"], 1),
            "mean_keypoints": totals["keypoints"] / len(pairs),
            **global_metrics(global_model),
        }
        print(name, json.dumps(report[name], indent=1), flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        temporary = args.out.with_name(args.out.name + ".tmp")
        temporary.write_text(json.dumps(report, indent=1) + "\n")
        os.replace(temporary, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
