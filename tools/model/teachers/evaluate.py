"""Measurements of the exported teachers with onnxruntime: retrieval on the evaluation scenes,
DISK matching against ground-truth epipolar geometry, and inference time."""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from .common import SCENES, View, fundamental_matrix, load_gray, read_scene, sampson_distance

# Covisibility from ground truth: same scene, optical axes within this angle, and camera centres
# closer than this fraction of the scene's viewing distance (median distance from the cameras to
# the point nearest to all optical axes).
COVISIBLE_MAX_ANGLE_DEG = 30.0
COVISIBLE_MAX_BASELINE = 0.5

NMS_RADIUS = 4
TOP_K = 2000
INLIER_PX = 2.0


@dataclasses.dataclass(frozen=True)
class RetrievalSet:
    queries: list[View]
    references: list[View]
    viewing_distance: dict[str, float]

    def covisible(self, query: View, reference: View) -> bool:
        if query.scene != reference.scene:
            return False
        cosine = float(np.clip(query.viewing_direction @ reference.viewing_direction, -1.0, 1.0))
        angle = np.degrees(np.arccos(cosine))
        baseline = np.linalg.norm(query.centre - reference.centre) / self.viewing_distance[query.scene]
        return angle <= COVISIBLE_MAX_ANGLE_DEG and baseline <= COVISIBLE_MAX_BASELINE


def viewing_distance(views: list[View]) -> float:
    """Median distance from the cameras to the least-squares intersection of their optical axes."""
    normal = np.zeros((3, 3))
    rhs = np.zeros(3)
    for view in views:
        projector = np.eye(3) - np.outer(view.viewing_direction, view.viewing_direction)
        normal += projector
        rhs += projector @ view.centre
    centre = np.linalg.solve(normal, rhs)
    return float(np.median([np.linalg.norm(v.centre - centre) for v in views]))


def retrieval_set() -> RetrievalSet:
    queries: list[View] = []
    references: list[View] = []
    distances: dict[str, float] = {}
    for name in SCENES:
        scene = read_scene(name)
        queries += [scene.views[n] for n in scene.queries]
        references += [scene.views[n] for n in scene.references]
        distances[name] = viewing_distance(list(scene.views.values()))
    return RetrievalSet(queries, references, distances)


def retrieval_metrics(data: RetrievalSet, query_descriptors: np.ndarray,
                      reference_descriptors: np.ndarray, ks: tuple[int, ...] = (1, 5)) -> dict:
    """Recall@k of the right scene and of a covisible reference, ranking every reference of every
    scene by descriptor dot product (the descriptors are L2-normalised)."""
    similarity = query_descriptors @ reference_descriptors.T
    ranking = np.argsort(-similarity, axis=1, kind="stable")
    result: dict = {"queries": len(data.queries), "references": len(data.references)}
    for k in ks:
        scene_hits = 0
        covisible_hits = 0
        for qi, query in enumerate(data.queries):
            top = [data.references[j] for j in ranking[qi, :k]]
            scene_hits += any(r.scene == query.scene for r in top)
            covisible_hits += any(data.covisible(query, r) for r in top)
        result[f"scene_recall@{k}"] = scene_hits / len(data.queries)
        result[f"covisible_recall@{k}"] = covisible_hits / len(data.queries)
    precisions = []
    for qi, query in enumerate(data.queries):
        relevant = np.array([data.covisible(query, data.references[j]) for j in ranking[qi]])
        if relevant.any():
            hits = np.cumsum(relevant)
            precisions.append(float(np.mean((hits / np.arange(1, len(relevant) + 1))[relevant])))
    # mAP over covisible references: still informative where recall@k saturates.
    result["covisible_mAP"] = float(np.mean(precisions)) if precisions else float("nan")
    per_query = []
    for qi, query in enumerate(data.queries):
        best = data.references[ranking[qi, 0]]
        per_query.append(f"{query.scene}/{query.name} -> {best.scene}/{best.name}")
    result["top1"] = per_query
    result["covisible_pairs"] = sum(data.covisible(q, r) for q in data.queries for r in data.references)
    return result


# Place-recognition proxy inside the training pool: images of one landmark under other viewpoints,
# seasons or day/night (WxBS, EVD, Sacre Coeur, Toronto, Berlin, Lund). Held out of k-means/PCA
# fitting, so that choices can be made without looking at the evaluation scenes.
VALIDATION_FOLDERS = ("wxbs_evd", "imc_sacre_coeur", "roma_assets", "opensfm_berlin_lund")


def validation_groups() -> dict[str, list]:
    """Landmark key -> image paths, for the groups of the proxy that hold two or more images."""
    from .common import IMAGE_SUFFIXES, TRAINPOOL_DIR

    groups: dict[str, list] = {}
    for folder in VALIDATION_FOLDERS:
        for path in sorted((TRAINPOOL_DIR / folder).iterdir()):
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            parts = path.stem.split("__")
            if parts[0] == "EVD":
                key = "EVD/" + parts[3]
            elif parts[0] == "WxBS":
                key = "WxBS/" + parts[2] + "/" + parts[3]
            elif "sacre_coeur" in path.stem:
                key = "sacre_coeur"
            elif path.stem.startswith("toronto"):
                key = "toronto"
            elif parts[0] in ("berlin", "lund"):
                key = parts[0]
            else:
                key = path.stem  # a singleton: distractor only
            groups.setdefault(key, []).append(path)
    return groups


def validation_metrics(descriptors: dict, groups: dict[str, list]) -> dict:
    """Leave-one-out recall@1/@5 over the proxy: every image of a multi-image group queries all
    other proxy images; a hit is an image of its own group. 'pairs' restricts to WxBS/EVD."""
    paths = [p for members in groups.values() for p in members]
    key_of = {p: k for k, members in groups.items() for p in members}
    matrix = np.stack([descriptors[p] for p in paths])
    similarity = matrix @ matrix.T
    np.fill_diagonal(similarity, -np.inf)
    ranking = np.argsort(-similarity, axis=1, kind="stable")
    result = {}
    for subset, keep in (("all", lambda k: True), ("pairs", lambda k: k.startswith(("WxBS", "EVD")))):
        queries = [i for i, p in enumerate(paths) if len(groups[key_of[p]]) > 1 and keep(key_of[p])]
        for k in (1, 5):
            hits = sum(any(key_of[paths[j]] == key_of[paths[i]] for j in ranking[i, :k]) for i in queries)
            result[f"proxy_{subset}_recall@{k}"] = hits / max(len(queries), 1)
        result[f"proxy_{subset}_queries"] = len(queries)
    return result


def global_descriptors(session, views: list[View], height: int, width: int) -> np.ndarray:
    rows = []
    for view in views:
        image = load_gray(view.path, height, width)[None, None]
        rows.append(session.run(["global_descriptor"], {"image": image})[0][0])
    return np.stack(rows)


def detect(scores: np.ndarray, radius: int = NMS_RADIUS, top_k: int = TOP_K) -> np.ndarray:
    """Runtime's detector: keep pixels that are the maximum of their (2r+1)^2 window, then the
    top_k by score. Returns integer (x, y) [N, 2], best first."""
    height, width = scores.shape
    padded = np.pad(scores, radius, mode="constant", constant_values=-np.inf)
    window_max = np.full_like(scores, -np.inf)
    # Separable max filter: rows, then columns.
    row_max = np.full((height + 2 * radius, width), -np.inf, dtype=scores.dtype)
    for dx in range(2 * radius + 1):
        row_max = np.maximum(row_max, padded[:, dx:dx + width])
    for dy in range(2 * radius + 1):
        window_max = np.maximum(window_max, row_max[dy:dy + height])
    ys, xs = np.nonzero(scores >= window_max)
    order = np.argsort(-scores[ys, xs], kind="stable")[:top_k]
    return np.stack([xs[order], ys[order]], axis=1)


def mutual_nearest_neighbours(desc1: np.ndarray, desc2: np.ndarray) -> np.ndarray:
    similarity = desc1 @ desc2.T
    forward = similarity.argmax(axis=1)
    backward = similarity.argmax(axis=0)
    mutual = backward[forward] == np.arange(len(desc1))
    return np.stack([np.nonzero(mutual)[0], forward[mutual]], axis=1)


def disk_features(session, view: View, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    image = load_gray(view.path, height, width)[None, None]
    scores, descriptors = session.run(["keypoint_scores", "local_descriptors"], {"image": image})
    keypoints = detect(scores[0, 0])
    # Stride 1: bilinear sampling at an integer pixel is the pixel itself.
    sampled = descriptors[0][:, keypoints[:, 1], keypoints[:, 0]].T
    sampled /= np.maximum(np.linalg.norm(sampled, axis=1, keepdims=True), 1e-12)
    return keypoints, sampled


def disk_pair_metrics(session, view1: View, view2: View, height: int, width: int) -> dict:
    """Mutual-NN matches of two views and the share within INLIER_PX of the GT epipolar geometry."""
    kp1, d1 = disk_features(session, view1, height, width)
    kp2, d2 = disk_features(session, view2, height, width)
    matches = mutual_nearest_neighbours(d1, d2)
    k1 = view1.camera.scaled_matrix(height, width)
    k2 = view2.camera.scaled_matrix(height, width)
    f = fundamental_matrix(view1, view2, k1, k2)
    # Pixel (i, j) covers [i, i+1) in COLMAP's convention, so its centre is at i + 0.5.
    x1 = kp1[matches[:, 0]].astype(np.float64) + 0.5
    x2 = kp2[matches[:, 1]].astype(np.float64) + 0.5
    error = sampson_distance(f, x1, x2)
    inliers = int(np.sum(error < INLIER_PX))
    return {
        "pair": f"{view1.scene}: {view1.name} / {view2.name}",
        "keypoints": [len(kp1), len(kp2)],
        "mutual_matches": len(matches),
        "within_2px": inliers,
        "precision": inliers / max(len(matches), 1),
        "median_error_px": float(np.median(error)) if len(error) else float("nan"),
    }


def disk_pairs(consecutive_per_scene: int = 3) -> list[tuple[View, View]]:
    """The first few consecutive reference pairs of every scene (fountain-P11 0000/0001 first)."""
    pairs = []
    for name in SCENES:
        scene = read_scene(name)
        refs = [scene.views[n] for n in scene.references]
        pairs += list(zip(refs[:-1], refs[1:]))[:consecutive_per_scene]
    return pairs


def median_latency(session, height: int, width: int, runs: int) -> float:
    """Median wall time in seconds over `runs` runs after one warm-up run."""
    image = np.random.default_rng(0).random((1, 1, height, width), dtype=np.float32)
    session.run(None, {"image": image})
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        session.run(None, {"image": image})
        times.append(time.perf_counter() - start)
    return statistics.median(times)
