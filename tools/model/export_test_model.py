#!/usr/bin/env python3
"""Exports the CI test model: a seeded, untrained HF-Net as fp32 and int8 ONNX files.

The network is the real architecture (width 0.75, D 128, NetVLAD) with seeded random weights, so
the Rust runtime's contract checks, parity tests against onnxruntime and int8 path run on the
same graph structure a trained model has. Batch-norm statistics are set from the calibration
images (one train-mode pass), as training would, and the BN affine terms keep the random network
well-conditioned (see seeded_model), so int8 ranges are realistic and small rounding differences
do not snowball.

Writes OUT/hfnet-test-fp32.onnx, OUT/hfnet-test-int8.onnx and OUT/hfnet-test.json (config,
sizes, sha256, calibration images). The same seed and images give the same files.

Usage: export_test_model.py --seed 0 --height 240 --width 320 --out build/models/test
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

import hfnet
import quantize

PREFIX = "hfnet-test"


def seeded_model(config: hfnet.HfNetConfig, seed: int) -> hfnet.HfNet:
    """HF-Net with deterministic random weights whose int8 and fp32 runs stay comparable.

    A random MobileNet with centred ReLU6 inputs is chaotic: 1 % noise per layer decorrelates
    layer 18 to a cosine of about 0.6, so one-LSB rounding differences between two runtimes
    would swamp any parity test. Shifting every ReLU6 input into its linear range (BN gamma in
    [0.5, 1], beta in [1, 2]) makes the network contractive like a trained one (cosine 0.999
    under the same noise) while some units still clip at 0; other BNs get gamma in [0.5, 1.5].
    """
    torch.manual_seed(seed)
    model = hfnet.HfNet(config)
    generator = torch.Generator().manual_seed(seed + 1)

    def uniform(n: int, low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, generator=generator)

    with torch.no_grad():
        before_relu6 = {id(m[1]) for m in model.modules() if isinstance(m, hfnet.ConvBnRelu6)}
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                n = module.num_features
                if id(module) in before_relu6:
                    module.weight.copy_(uniform(n, 0.5, 1.0))
                    module.bias.copy_(uniform(n, 1.0, 2.0))
                else:
                    module.weight.copy_(uniform(n, 0.5, 1.5))
                    module.bias.copy_(0.1 * torch.randn(n, generator=generator))
    return model


def calibrate_batch_norm(model: hfnet.HfNet, images: Sequence[np.ndarray]) -> None:
    """Sets every BN's running mean/variance to the statistics of one pass over images."""
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.reset_running_stats()
            module.momentum = None  # cumulative average: one batch -> exactly its statistics
    batch = torch.from_numpy(np.concatenate(images, axis=0))
    model.train()
    with torch.no_grad():
        model(batch)
    model.eval()


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv: Sequence[str] | None = None) -> int:
    defaults = hfnet.HfNetConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--out", type=Path, default=Path("build/models/test"))
    parser.add_argument("--width-multiplier", type=float, default=defaults.width)
    parser.add_argument("--descriptor-dim", type=int, default=defaults.descriptor_dim)
    parser.add_argument("--clusters", type=int, default=defaults.clusters)
    parser.add_argument(
        "--separable-heads", action="store_true", help="depthwise-separable 3x3 head convs"
    )
    parser.add_argument(
        "--global-dim", type=int, default=1024, help="G (the paper's 4096 is slow to export for CI)"
    )
    parser.add_argument("--opset", type=int, default=hfnet.DEFAULT_OPSET)
    parser.add_argument("--calib-dir", type=Path, default=quantize.DEFAULT_CALIB_DIR)
    parser.add_argument("--calib-count", type=int, default=quantize.DEFAULT_CALIB_COUNT)
    parser.add_argument(
        "--per-tensor",
        action="store_true",
        help="int8 weights with one scale per tensor instead of per channel",
    )
    parser.add_argument(
        "--uint8-activations",
        action="store_true",
        help="U8S8 instead of S8S8 (onnxruntime's fast x86 path)",
    )
    args = parser.parse_args(argv)

    try:
        torch.use_deterministic_algorithms(True)
        hfnet.check_input_size(args.height, args.width)
        config = hfnet.HfNetConfig(
            width=args.width_multiplier,
            descriptor_dim=args.descriptor_dim,
            clusters=args.clusters,
            global_dim=args.global_dim,
            separable_heads=args.separable_heads,
        )
        started = time.perf_counter()
        paths, images = quantize.load_calibration_images(
            args.calib_dir, args.calib_count, args.height, args.width
        )
        model = seeded_model(config, args.seed)
        calibrate_batch_norm(model, images)

        fp32_path = args.out / f"{PREFIX}-fp32.onnx"
        int8_path = args.out / f"{PREFIX}-int8.onnx"
        metadata = {
            "hfloc.seed": str(args.seed),
            "hfloc.weights": "seeded random (untrained test model)",
        }
        hfnet.export_onnx(model, fp32_path, args.height, args.width, args.opset, metadata)
        fp32_seconds = time.perf_counter() - started
        quantize.quantize_int8(
            fp32_path,
            int8_path,
            images,
            per_channel=not args.per_tensor,
            unsigned_activations=args.uint8_activations,
        )
        total_seconds = time.perf_counter() - started
    except (ValueError, OSError, RuntimeError) as error:
        print(f"export_test_model.py: error: {error}", file=sys.stderr)
        return 1

    try:
        calib_names = [str(p.relative_to(args.calib_dir)) for p in paths]
    except ValueError:
        calib_names = [str(p) for p in paths]
    manifest = {
        "config": {
            "width": config.width,
            "descriptor_dim": config.descriptor_dim,
            "detector_hidden": config.detector_hidden,
            "clusters": config.clusters,
            "global_dim": config.global_dim,
        },
        "seed": args.seed,
        "input": {"name": hfnet.INPUT_NAME, "shape": [1, 1, args.height, args.width]},
        "outputs": hfnet.expected_output_shapes(config, args.height, args.width),
        "opset": args.opset,
        "int8": {
            "format": "QOperator",
            "weights": "int8 symmetric, "
            + ("per tensor" if args.per_tensor else "per output channel"),
            "activations": "uint8" if args.uint8_activations else "int8",
            "calibration": calib_names,
        },
        "files": {
            p.name: {"bytes": p.stat().st_size, "sha256": sha256(p)} for p in (fp32_path, int8_path)
        },
    }
    manifest_path = args.out / f"{PREFIX}.json"
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    for path in (fp32_path, int8_path):
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    print(
        f"fp32 export {fp32_seconds:.1f} s, with int8 {total_seconds:.1f} s; manifest {manifest_path}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
