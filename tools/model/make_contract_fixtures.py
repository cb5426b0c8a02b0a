"""Tiny ONNX models that break the model contract in one way each, for the runtime's tests.

    .venv/bin/python tools/model/make_contract_fixtures.py --out DIR

Each model maps `image` [1,1,H,W] through a few standard ops to outputs with the wrong name,
rank or stride; the Rust tests check that loading each fails with a message naming the output.
"""

import argparse
from pathlib import Path

import onnx
from onnx import TensorProto, helper

H, W = 64, 96


def model(name, inputs_name, outputs, nodes):
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info(inputs_name, TensorProto.FLOAT, [1, 1, H, W])],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs],
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def pool(src, dst, k):
    return helper.make_node("MaxPool", [src], [dst], kernel_shape=[k, k], strides=[k, k])


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    out = parser.parse_args().out
    out.mkdir(parents=True, exist_ok=True)
    fixtures = {
        # An output the contract does not know.
        "unknown-output": model("u", "image", [("logits", [1, 1, H // 8, W // 8])], [pool("image", "logits", 8)]),
        # keypoint_scores without local_descriptors.
        "missing-descriptors": model(
            "m", "image", [("keypoint_scores", [1, 1, H, W])], [helper.make_node("Identity", ["image"], ["keypoint_scores"])]
        ),
        # global_descriptor of rank 4.
        "global-wrong-rank": model(
            "g", "image", [("global_descriptor", [1, 1, H // 8, W // 8])], [pool("image", "global_descriptor", 8)]
        ),
        # Input not named `image`.
        "wrong-input-name": model(
            "i", "data", [("global_descriptor", [1, 1, H // 8, W // 8])], [pool("data", "global_descriptor", 8)]
        ),
    }
    for name, m in fixtures.items():
        onnx.save(m, out / f"{name}.onnx")
    print(f"wrote {len(fixtures)} fixtures ({H}x{W}) to {out}")


if __name__ == "__main__":
    main()
