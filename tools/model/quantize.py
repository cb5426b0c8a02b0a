#!/usr/bin/env python3
"""Static int8 quantisation of a contract model into the form tract 0.23 runs with integer kernels.

tract executes QOperator graphs (QLinearConv, QLinearMatMul between QuantizeLinear and
DequantizeLinear) with real int8 kernels, runs QDQ graphs in f32, lacks the com.microsoft ops
(QLinearAdd, QGemm, QLinearSoftmax, ...), and miscompiles a Softmax sitting between a
DequantizeLinear and a QuantizeLinear. So: QOperator format, only Conv/MatMul/Clip/Relu quantised
(residual Adds stay float between DequantizeLinear and QuantizeLinear), every Softmax kept float
with float neighbours, and the result checked for all of that before it is written.

onnxruntime 1.20's quantize_static does not optimise the graph itself (the old optimize_model flag
is gone; quant_pre_process is the only optimising step and it is not called here), so no fused
com.microsoft nodes appear; check_int8_graph asserts it anyway.

Usage: quantize.py --model M-fp32.onnx --out M-int8.onnx [--calib-dir DIR] [--calib-count 16]
"""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import tempfile
from pathlib import Path
from typing import Dict, Iterable, List, Sequence, Set

import numpy as np
import onnx

from images import load_gray, pick_images

QUANTIZED_OP_TYPES = ["Conv", "MatMul", "Clip", "Relu"]
#: The standard-domain quantised ops tract 0.23 executes with integer kernels.
INT8_OPS = {"QLinearConv", "QLinearMatMul", "QuantizeLinear", "DequantizeLinear"}
#: Ops that only move data; a Softmax "touches" a quantised op through any chain of these.
_LAYOUT_OPS = {"Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze", "Identity"}
_STANDARD_DOMAINS = {"", "ai.onnx"}
DEFAULT_CALIB_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "trainpool"
DEFAULT_CALIB_COUNT = 16


def input_size(model: onnx.ModelProto) -> tuple[int, int]:
    """(H, W) of the model's fixed [1, 1, H, W] 'image' input."""
    inputs = {i.name: i for i in model.graph.input}
    if "image" not in inputs:
        raise ValueError(f"model has no 'image' input (inputs: {sorted(inputs)})")
    dims = [d.dim_value for d in inputs["image"].type.tensor_type.shape.dim]
    if len(dims) != 4 or dims[:2] != [1, 1] or min(dims) <= 0:
        raise ValueError(f"model input 'image' has shape {dims}, expected a fixed [1, 1, H, W]")
    return dims[2], dims[3]


def _consumers(graph: onnx.GraphProto) -> Dict[str, List[onnx.NodeProto]]:
    table: Dict[str, List[onnx.NodeProto]] = collections.defaultdict(list)
    for node in graph.node:
        for name in node.input:
            table[name].append(node)
    return table


def _producers(graph: onnx.GraphProto) -> Dict[str, onnx.NodeProto]:
    return {out: node for node in graph.node for out in node.output}


def _upstream_through_layout(
    tensor: str, producers: Dict[str, onnx.NodeProto]
) -> onnx.NodeProto | None:
    node = producers.get(tensor)
    while node is not None and node.op_type in _LAYOUT_OPS:
        node = producers.get(node.input[0])
    return node


def _downstream_through_layout(
    tensor: str, consumers: Dict[str, List[onnx.NodeProto]]
) -> Iterable[onnx.NodeProto]:
    for node in consumers.get(tensor, []):
        if node.op_type in _LAYOUT_OPS:
            yield from _downstream_through_layout(node.output[0], consumers)
        else:
            yield node


def softmax_neighbours(model: onnx.ModelProto) -> Set[str]:
    """Names of the nodes feeding or fed by a Softmax (through layout ops): they must stay float."""
    graph = model.graph
    producers, consumers = _producers(graph), _consumers(graph)
    names: Set[str] = set()
    for node in graph.node:
        if node.op_type != "Softmax":
            continue
        names.add(node.name)
        upstream = _upstream_through_layout(node.input[0], producers)
        if upstream is not None:
            names.add(upstream.name)
        names.update(n.name for n in _downstream_through_layout(node.output[0], consumers))
    return names


class _ImageReader:
    """onnxruntime CalibrationDataReader over preloaded [1, 1, H, W] images."""

    def __init__(self, images: Sequence[np.ndarray]) -> None:
        self._images = list(images)
        self._next = 0

    def get_next(self):
        if self._next >= len(self._images):
            return None
        image = self._images[self._next]
        self._next += 1
        return {"image": image}

    def rewind(self) -> None:
        self._next = 0


def load_calibration_images(
    root: Path, count: int, height: int, width: int
) -> tuple[List[Path], List[np.ndarray]]:
    paths = pick_images(root, count)
    return paths, [load_gray(p, height, width) for p in paths]


def depthwise_convolutions(model: onnx.ModelProto) -> Set[str]:
    """Names of the grouped (depthwise) Conv nodes."""
    names = set()
    for node in model.graph.node:
        if node.op_type == "Conv":
            group = next((a.i for a in node.attribute if a.name == "group"), 1)
            if group > 1:
                names.add(node.name)
    return names


def quantize_int8(
    fp32_path: Path,
    int8_path: Path,
    calibration: Sequence[np.ndarray],
    per_channel: bool = True,
    unsigned_activations: bool = False,
    float_depthwise: bool = False,
) -> None:
    """Quantises fp32_path to int8_path (QOperator, MinMax ranges) and checks the result.

    Weights are symmetric int8; activations int8 by default (tract's kernels are i8 x i8, so u8
    activations would be re-offset at every conv) or uint8 (U8S8, onnxruntime's fast x86 path).
    float_depthwise keeps depthwise convolutions in f32 (mixed precision): tract 0.23 runs an int8
    depthwise Conv as Im2col plus one GEMM per group, far slower than its f32 depthwise kernel.
    """
    model = onnx.load(str(fp32_path))
    unnamed = [n.op_type for n in model.graph.node if not n.name]
    if unnamed:
        raise ValueError(
            f"{fp32_path}: nodes without names ({unnamed[:5]}) cannot be excluded by name"
        )
    keep_float = softmax_neighbours(model)
    if float_depthwise:
        keep_float |= depthwise_convolutions(model)
    keep_float = sorted(keep_float)
    int8_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hfloc-quant-") as scratch:
        # quantize_static writes its augmented calibration model next to the output: keep it out.
        staged = Path(scratch) / int8_path.name
        # onnxruntime logs advice on the root logger (pre-processing, QDQ on x64) that does not
        # apply here; keep errors only while it runs.
        root_logger = logging.getLogger()
        saved_level = root_logger.level
        root_logger.setLevel(logging.ERROR)
        try:
            _quantize_static_qoperator(
                fp32_path, staged, calibration, per_channel, unsigned_activations, keep_float
            )
        finally:
            root_logger.setLevel(saved_level)
        quantized = onnx.load(str(staged))
    _drop_unused_opset_imports(quantized)
    # The quantiser records every intermediate shape for its calibration size; without them the
    # runtime can run the file at another input size, as it can the fp32 model.
    del quantized.graph.value_info[:]
    quantized.producer_name = "hfloc tools/model quantize.py"
    quantized.producer_version = ""
    check_int8_graph(quantized)
    onnx.checker.check_model(quantized, full_check=True)
    onnx.save(quantized, str(int8_path))


def _quantize_static_qoperator(
    fp32_path: Path,
    staged: Path,
    calibration: Sequence[np.ndarray],
    per_channel: bool,
    unsigned_activations: bool,
    keep_float: List[str],
) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(
        str(fp32_path),
        str(staged),
        _ImageReader(calibration),
        quant_format=QuantFormat.QOperator,
        op_types_to_quantize=QUANTIZED_OP_TYPES,
        per_channel=per_channel,
        reduce_range=False,
        activation_type=QuantType.QUInt8 if unsigned_activations else QuantType.QInt8,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=keep_float,
        calibrate_method=CalibrationMethod.MinMax,
        extra_options={
            # Only weight x activation products become QLinearMatMul; activation x activation
            # ones (NetVLAD's aggregation) stay float.
            "MatMulConstBOnly": True,
            "ActivationSymmetric": False,
            "WeightSymmetric": True,
        },
    )


def _drop_unused_opset_imports(model: onnx.ModelProto) -> None:
    # onnxruntime declares com.microsoft even when it emitted no such node; tract need not see it.
    used = {n.domain for n in model.graph.node} | _STANDARD_DOMAINS
    kept = [o for o in model.opset_import if o.domain in used]
    del model.opset_import[:]
    model.opset_import.extend(kept)


def check_int8_graph(model: onnx.ModelProto) -> None:
    """Raises ValueError unless the graph is an int8 model tract 0.23 runs with integer kernels."""
    foreign = sorted(
        {f"{n.domain}.{n.op_type}" for n in model.graph.node if n.domain not in _STANDARD_DOMAINS}
    )
    if foreign:
        raise ValueError(f"int8 graph uses non-standard-domain ops {foreign}; tract lacks them")
    quant_ops = {n.op_type for n in model.graph.node if n.op_type.startswith("QLinear")}
    if "QLinearConv" not in quant_ops:
        raise ValueError("int8 graph has no QLinearConv: nothing was quantised")
    unexpected = sorted(quant_ops - INT8_OPS)
    if unexpected:
        raise ValueError(f"int8 graph uses quantised ops {unexpected} beyond {sorted(INT8_OPS)}")
    producers, consumers = _producers(model.graph), _consumers(model.graph)
    for node in model.graph.node:
        if node.op_type != "Softmax":
            continue
        upstream = _upstream_through_layout(node.input[0], producers)
        downstream = list(_downstream_through_layout(node.output[0], consumers))
        if (upstream is not None and upstream.op_type == "DequantizeLinear") or any(
            d.op_type == "QuantizeLinear" for d in downstream
        ):
            raise ValueError(
                f"Softmax {node.name} borders quantised tensors; tract miscompiles that"
            )


def op_histogram(model: onnx.ModelProto) -> Dict[str, int]:
    return dict(sorted(collections.Counter(n.op_type for n in model.graph.node).items()))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="fp32 contract model")
    parser.add_argument("--out", type=Path, required=True, help="int8 model to write")
    parser.add_argument("--calib-dir", type=Path, default=DEFAULT_CALIB_DIR)
    parser.add_argument("--calib-count", type=int, default=DEFAULT_CALIB_COUNT)
    parser.add_argument(
        "--per-tensor",
        action="store_true",
        help="one weight scale per tensor instead of per output channel",
    )
    parser.add_argument(
        "--uint8-activations",
        action="store_true",
        help="U8S8 instead of S8S8 (onnxruntime's fast x86 path)",
    )
    parser.add_argument(
        "--float-depthwise",
        action="store_true",
        help="mixed precision: depthwise convolutions stay f32 (tract's fast depthwise kernel)",
    )
    args = parser.parse_args(argv)
    try:
        height, width = input_size(onnx.load(str(args.model), load_external_data=False))
        _, images = load_calibration_images(args.calib_dir, args.calib_count, height, width)
        quantize_int8(
            args.model,
            args.out,
            images,
            per_channel=not args.per_tensor,
            unsigned_activations=args.uint8_activations,
            float_depthwise=args.float_depthwise,
        )
    except (ValueError, OSError) as error:
        print(f"quantize.py: error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
