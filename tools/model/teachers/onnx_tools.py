"""Small ONNX clean-ups applied after torch.onnx.export, and onnxruntime helpers."""

from __future__ import annotations

import pathlib

import numpy as np
import onnx
from onnx import numpy_helper


def _constant_values(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    values = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant":
            for attribute in node.attribute:
                if attribute.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(attribute.t)
    return values


def strip_zero_pads(model: onnx.ModelProto) -> int:
    """Remove constant-mode Pad nodes whose pads are all zero (torch 1.13 puts one before every
    avg_pool2d); each is a full copy of a feature map at run time. Returns how many went."""
    constants = _constant_values(model)
    renamed: dict[str, str] = {}
    kept = []
    removed = 0
    for node in model.graph.node:
        if node.op_type == "Pad" and len(node.input) >= 2 and node.input[1] in constants:
            pads = constants[node.input[1]]
            mode = next((a.s for a in node.attribute if a.name == "mode"), b"constant")
            graph_outputs = {o.name for o in model.graph.output}
            if mode == b"constant" and not np.any(pads) and node.output[0] not in graph_outputs:
                renamed[node.output[0]] = renamed.get(node.input[0], node.input[0])
                removed += 1
                continue
        kept.append(node)
    for node in kept:
        for index, name in enumerate(node.input):
            if name in renamed:
                node.input[index] = renamed[name]
    del model.graph.node[:]
    model.graph.node.extend(kept)
    _drop_unused_constants(model)
    return removed


def _drop_unused_constants(model: onnx.ModelProto) -> None:
    used = {name for node in model.graph.node for name in node.input}
    used |= {o.name for o in model.graph.output}
    kept = [n for n in model.graph.node if n.op_type != "Constant" or n.output[0] in used]
    del model.graph.node[:]
    model.graph.node.extend(kept)


def finalize(path: pathlib.Path, doc: str, props: dict[str, str]) -> onnx.ModelProto:
    """Clean an exported file in place, stamp doc string and hfloc.* metadata, and check it."""
    model = onnx.load(str(path))
    strip_zero_pads(model)
    model.doc_string = doc
    # torch stamps its own version into producer_version; keep the file a function of the weights.
    model.producer_name = "hfloc tools/model/teachers"
    model.producer_version = ""
    del model.metadata_props[:]
    for key, value in sorted(props.items()):
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return model


def session(path: pathlib.Path, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def io_shapes(model: onnx.ModelProto) -> dict[str, list[int]]:
    def dims(value_info) -> list[int]:
        return [d.dim_value for d in value_info.type.tensor_type.shape.dim]

    shapes = {i.name: dims(i) for i in model.graph.input}
    shapes.update({o.name: dims(o) for o in model.graph.output})
    return shapes
