#!/usr/bin/env python3
"""Runs an ONNX model in onnxruntime on one input and dumps every output as raw f32.

The reference side of the Rust parity tests: the test writes the exact tensor it feeds tract as
raw little-endian f32, this script runs onnxruntime on the same bytes, and the test compares.
With --repeat it also times the run (median ms per run, after one warm-up) for side-by-side
numbers with tract.

Usage:
  ort_run.py --model M.onnx --input in.f32 --shape 1,1,H,W --out DIR [--threads N] [--repeat R]
  ort_run.py --model M.onnx --image x.jpg [--height H --width W] --out DIR ...

Writes DIR/<output_name>.f32 for each output and DIR/outputs.json (names, shapes, timing).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import List, Sequence

import numpy as np

_OPT_LEVELS = ("disable", "basic", "extended", "all")


def parse_shape(text: str) -> List[int]:
    try:
        dims = [int(d) for d in text.split(",")]
    except ValueError:
        raise ValueError(f"--shape {text!r} is not a comma-separated list of integers") from None
    if not dims or min(dims) <= 0:
        raise ValueError(f"--shape {text!r} must list positive dimensions")
    return dims


def read_raw_f32(path: Path, shape: Sequence[int]) -> np.ndarray:
    expected = int(np.prod(shape)) * 4
    try:
        actual = path.stat().st_size
    except OSError as error:
        raise ValueError(f"cannot read input tensor {path}: {error}") from error
    if actual != expected:
        raise ValueError(
            f"input tensor {path} holds {actual} bytes, shape {list(shape)} needs {expected} (f32)"
        )
    return np.fromfile(path, dtype="<f4").reshape(shape)


def make_session(model: Path, threads: int, opt_level: str):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[opt_level]
    options.log_severity_level = 3  # errors only: keep the tool's output parseable
    try:
        return ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own exception types for bad models
        raise ValueError(f"onnxruntime cannot load {model}: {error}") from error


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--input", type=Path, help="raw little-endian f32 tensor")
    source.add_argument("--image", type=Path, help="image file: grayscale, bilinear resize, [0, 1]")
    parser.add_argument("--shape", help="shape of --input, e.g. 1,1,240,320")
    parser.add_argument(
        "--height", type=int, help="resize height for --image (default: the model's)"
    )
    parser.add_argument("--width", type=int, help="resize width for --image (default: the model's)")
    parser.add_argument(
        "--out", type=Path, required=True, help="folder for <output>.f32 and outputs.json"
    )
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    parser.add_argument("--repeat", type=int, default=0, help="timed runs after one warm-up")
    parser.add_argument(
        "--opt-level", choices=_OPT_LEVELS, default="all", help="onnxruntime graph optimisation"
    )
    args = parser.parse_args(argv)

    try:
        if args.threads < 1:
            raise ValueError(f"--threads must be at least 1, got {args.threads}")
        if args.repeat < 0:
            raise ValueError(f"--repeat must not be negative, got {args.repeat}")
        session = make_session(args.model, args.threads, args.opt_level)
        (model_input,) = session.get_inputs()
        model_shape = model_input.shape
        if args.input is not None:
            if args.shape is None:
                raise ValueError("--input needs --shape")
            tensor = read_raw_f32(args.input, parse_shape(args.shape))
        else:
            from images import load_gray

            fixed = len(model_shape) == 4 and all(isinstance(d, int) for d in model_shape[2:])
            height = args.height or (model_shape[2] if fixed else None)
            width = args.width or (model_shape[3] if fixed else None)
            if height is None or width is None:
                raise ValueError(
                    f"model input shape {model_shape} is not fixed: pass --height and --width"
                )
            tensor = load_gray(args.image, height, width)
        if len(model_shape) != tensor.ndim or any(
            isinstance(m, int) and m != t for m, t in zip(model_shape, tensor.shape)
        ):
            raise ValueError(
                f"input shape {list(tensor.shape)} does not fit "
                f"model input '{model_input.name}' {model_shape}"
            )
        feed = {model_input.name: tensor}
        names = [o.name for o in session.get_outputs()]
        outputs = session.run(names, feed)
        timings: List[float] = []
        for _ in range(args.repeat):
            started = time.perf_counter()
            session.run(names, feed)
            timings.append((time.perf_counter() - started) * 1e3)

        args.out.mkdir(parents=True, exist_ok=True)
        for name, value in zip(names, outputs):
            np.ascontiguousarray(value, dtype="<f4").tofile(args.out / f"{name}.f32")
        report = {
            "model": str(args.model),
            "input": {"name": model_input.name, "shape": list(tensor.shape)},
            "outputs": [{"name": n, "shape": list(v.shape)} for n, v in zip(names, outputs)],
            "threads": args.threads,
            "opt_level": args.opt_level,
        }
        if timings:
            report["repeat"] = args.repeat
            report["median_ms"] = statistics.median(timings)
            report["min_ms"] = min(timings)
        (args.out / "outputs.json").write_text(json.dumps(report, indent=2) + "\n")
    except (ValueError, OSError) as error:
        print(f"ort_run.py: error: {error}", file=sys.stderr)
        return 1
    summary = ", ".join(f"{o['name']} {o['shape']}" for o in report["outputs"])
    timing = f"; median {report['median_ms']:.2f} ms over {args.repeat} runs" if timings else ""
    print(f"wrote {summary} to {args.out}{timing}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
