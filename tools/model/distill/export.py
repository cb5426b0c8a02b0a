"""Export the trained student to the model contract: fp32 ONNX and int8 (QOperator) ONNX.

The fp32 file is checked against PyTorch in onnxruntime before anything is replaced; both files are
written to a temporary name and renamed, so a failed export leaves the committed models intact.
The int8 model is calibrated on trainpool images (never on evaluation scenes).

Usage: python -m distill.export [--checkpoint build/cache/distill/run/checkpoint.pt] [--out models]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import hfnet  # noqa: E402
import quantize  # noqa: E402
from hfnet import HfNetConfig  # noqa: E402
from distill.targets import CACHE_ROOT, crop_resize, is_validation, pool_images  # noqa: E402
from teachers.common import sha256  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[3]
#: Max |ONNX - PyTorch| on a real image before the export is refused.
TOLERANCE = {"keypoint_scores": 1e-3, "local_descriptors": 1e-4, "global_descriptor": 1e-4}


class ExportError(RuntimeError):
    """The export cannot go on; the message names the file or check at fault."""


def calibration_images(count: int, height: int, width: int) -> list[np.ndarray]:
    """count training-split pool images spread over the sorted pool, as [1, 1, H, W] floats."""
    paths = [p for p in pool_images() if not is_validation(p)]
    step = len(paths) / count
    chosen = [paths[int(i * step)] for i in range(count)]
    return [(crop_resize(p, height, width).astype(np.float32) / 255.0)[None, None] for p in chosen]


def verify(model: hfnet.HfNet, path: pathlib.Path, image: np.ndarray) -> dict[str, float]:
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    produced = session.run(list(hfnet.OUTPUT_NAMES), {"image": image})
    with torch.no_grad():
        reference = [t.numpy() for t in model.eval()(torch.from_numpy(image))]
    errors = {}
    for name, a, b in zip(hfnet.OUTPUT_NAMES, produced, reference):
        errors[name] = float(np.abs(a - b).max())
        if errors[name] > TOLERANCE[name]:
            raise ExportError(f"{path}: {name} differs from PyTorch by {errors[name]:.2e}")
    return errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=pathlib.Path, default=CACHE_ROOT / "run" / "checkpoint.pt")
    parser.add_argument("--out", type=pathlib.Path, default=REPO_ROOT / "models")
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--calib-count", type=int, default=32)
    parser.add_argument("--full-int8", action="store_true",
                        help="quantise depthwise convolutions too (slower in tract 0.23, see MODEL.md)")
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        raise ExportError(f"checkpoint {args.checkpoint} is missing: run python -m distill.train")
    state = torch.load(args.checkpoint, map_location="cpu")
    model = hfnet.HfNet(HfNetConfig(**state["config"]))
    model.load_state_dict(state["model"])
    model.eval()
    steps = state["step"]

    metadata = {
        "hfloc.weights": f"hfloc distillation (tools/model/distill), {steps} steps from DISK + "
                         "GeM-MobileNetV2 teachers on shared/trainpool; ImageNet MobileNetV2-1.0 init",
        "hfloc.training_steps": str(steps),
        "hfloc.training_input_size": "240x320",
    }
    args.out.mkdir(parents=True, exist_ok=True)
    fp32_path = args.out / "hfnet-fp32.onnx"
    int8_path = args.out / "hfnet-int8.onnx"
    image = calibration_images(1, args.height, args.width)[0]
    with tempfile.TemporaryDirectory(prefix="hfloc-export-", dir=args.out) as scratch:
        staged_fp32 = pathlib.Path(scratch) / fp32_path.name
        staged_int8 = pathlib.Path(scratch) / int8_path.name
        hfnet.export_onnx(model, staged_fp32, args.height, args.width, metadata=metadata)
        errors = verify(model, staged_fp32, image)
        quantize.quantize_int8(staged_fp32, staged_int8,
                               calibration_images(args.calib_count, args.height, args.width),
                               float_depthwise=not args.full_int8)
        os.replace(staged_fp32, fp32_path)
        os.replace(staged_int8, int8_path)
    summary = {
        "config": state["config"],
        "input_size": f"{args.height}x{args.width}",
        "training_steps": steps,
        "fp32_vs_pytorch_max_abs": errors,
        "int8": "full" if args.full_int8 else "mixed (depthwise f32)",
        "calibration_images": args.calib_count,
        "files": {p.name: {"bytes": p.stat().st_size, "sha256": sha256(p)} for p in (fp32_path, int8_path)},
    }
    temporary = args.out / "hfnet.json.tmp"
    temporary.write_text(json.dumps(summary, indent=1) + "\n")
    os.replace(temporary, args.out / "hfnet.json")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ExportError, ValueError, OSError) as error:
        print(f"distill.export: error: {error}", file=sys.stderr)
        sys.exit(1)
