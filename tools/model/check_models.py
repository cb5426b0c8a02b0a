#!/usr/bin/env python3
"""Sanity-checks contract models in onnxruntime and measures how closely int8 follows fp32.

For each image: output shapes against the contract, unit norms of the descriptors, and, when an
int8 model is given, cosine similarity of its local descriptors (per cell) and global descriptor
to fp32's, plus keypoint agreement (the 65-way cell argmax, and the overlap of the top-k pixels of
the dense score map after the runtime's softmax / dustbin drop / depth-to-space). Also prints
opset and op-type histograms. Exits non-zero when a contract check fails.

Usage: check_models.py --fp32 M-fp32.onnx [--int8 M-int8.onnx] [--image-dir DIR --count 4]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np
import onnx

from images import load_gray, pick_images
from ort_run import make_session
from quantize import check_int8_graph, input_size, op_histogram

DEFAULT_IMAGE_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "datasets"
NORM_TOLERANCE = 1e-3
TOP_K = 1000


def dense_scores(logits: np.ndarray) -> np.ndarray:
    """[1, 65, h, w] cell logits -> [8h, 8w] scores, as the runtime decodes them."""
    shifted = logits[0] - logits[0].max(axis=0, keepdims=True)
    prob = np.exp(shifted)
    prob /= prob.sum(axis=0, keepdims=True)
    cells = prob[:64]  # drop the dustbin
    _, h, w = cells.shape
    return cells.reshape(8, 8, h, w).transpose(2, 0, 3, 1).reshape(h * 8, w * 8)


def top_k_overlap(a: np.ndarray, b: np.ndarray, k: int) -> float:
    top_a = set(np.argpartition(a.ravel(), -k)[-k:].tolist())
    top_b = set(np.argpartition(b.ravel(), -k)[-k:].tolist())
    return len(top_a & top_b) / k


def contract_problems(outputs: Dict[str, np.ndarray], height: int, width: int) -> List[str]:
    problems = []
    cells = (height // 8, width // 8)
    kp = outputs.get("keypoint_scores")
    desc = outputs.get("local_descriptors")
    glob = outputs.get("global_descriptor")
    if (kp is None) != (desc is None):
        problems.append("keypoint_scores and local_descriptors must come together")
    if kp is not None and kp.shape not in ((1, 65, *cells), (1, 1, height, width)):
        problems.append(f"keypoint_scores shape {kp.shape}")
    if desc is not None:
        if desc.ndim != 4 or desc.shape[0] != 1:
            problems.append(f"local_descriptors shape {desc.shape}")
        else:
            norms = np.linalg.norm(desc[0], axis=0)
            if np.abs(norms - 1).max() > NORM_TOLERANCE:
                problems.append(f"local descriptor norms in [{norms.min():.4f}, {norms.max():.4f}]")
    if glob is not None:
        if glob.ndim != 2 or glob.shape[0] != 1:
            problems.append(f"global_descriptor shape {glob.shape}")
        elif abs(np.linalg.norm(glob) - 1) > NORM_TOLERANCE:
            problems.append(f"global descriptor norm {np.linalg.norm(glob):.4f}")
    if kp is None and glob is None:
        problems.append("model carries neither the local pair nor the global descriptor")
    return problems


def agreement(fp32: Dict[str, np.ndarray], int8: Dict[str, np.ndarray]) -> Dict[str, float]:
    result: Dict[str, float] = {}
    if "local_descriptors" in fp32:
        cos = np.sum(fp32["local_descriptors"][0] * int8["local_descriptors"][0], axis=0)
        result["local_cos_mean"] = float(cos.mean())
        result["local_cos_p05"] = float(np.percentile(cos, 5))
        result["local_cos_min"] = float(cos.min())
    if "global_descriptor" in fp32:
        result["global_cos"] = float(np.sum(fp32["global_descriptor"] * int8["global_descriptor"]))
    if "keypoint_scores" in fp32 and fp32["keypoint_scores"].shape[1] == 65:
        a, b = fp32["keypoint_scores"][0], int8["keypoint_scores"][0]
        result["cell_argmax_agreement"] = float(np.mean(a.argmax(axis=0) == b.argmax(axis=0)))
        result["logit_max_abs_diff"] = float(np.abs(a - b).max())
        sa, sb = dense_scores(fp32["keypoint_scores"]), dense_scores(int8["keypoint_scores"])
        result["score_correlation"] = float(np.corrcoef(sa.ravel(), sb.ravel())[0, 1])
        result[f"top{TOP_K}_overlap"] = top_k_overlap(sa, sb, TOP_K)
    return result


def run(session, tensor: np.ndarray) -> Dict[str, np.ndarray]:
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, {session.get_inputs()[0].name: tensor})))


def describe(path: Path) -> Dict[str, object]:
    model = onnx.load(str(path))
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "opset": {o.domain or "ai.onnx": o.version for o in model.opset_import},
        "ops": op_histogram(model),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fp32", type=Path, required=True)
    parser.add_argument("--int8", type=Path)
    parser.add_argument("--image-dir", type=Path, default=DEFAULT_IMAGE_DIR)
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    try:
        height, width = input_size(onnx.load(str(args.fp32), load_external_data=False))
        report: Dict[str, object] = {"fp32": describe(args.fp32)}
        sessions = {"fp32": make_session(args.fp32, args.threads, "all")}
        if args.int8 is not None:
            check_int8_graph(onnx.load(str(args.int8)))
            report["int8"] = describe(args.int8)
            sessions["int8"] = make_session(args.int8, args.threads, "all")
        problems: List[str] = []
        per_image = []
        for path in pick_images(args.image_dir, args.count):
            tensor = load_gray(path, height, width)
            outputs = {kind: run(session, tensor) for kind, session in sessions.items()}
            for kind, values in outputs.items():
                problems += [
                    f"{kind} {path.name}: {p}" for p in contract_problems(values, height, width)
                ]
            entry: Dict[str, object] = {"image": str(path)}
            if "int8" in outputs:
                entry.update(agreement(outputs["fp32"], outputs["int8"]))
            per_image.append(entry)
        report["images"] = per_image
        report["problems"] = problems
    except (ValueError, OSError) as error:
        print(f"check_models.py: error: {error}", file=sys.stderr)
        return 1
    print(json.dumps(report, indent=2))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
