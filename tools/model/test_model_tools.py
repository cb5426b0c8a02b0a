"""Tests for the model tools; stdlib unittest so they need nothing beyond setup.sh's environment.

Run: .venv/bin/python -m unittest discover -s tools/model -p 'test_*.py'
They build small HF-Nets (small input, small G) so the whole suite takes seconds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import torch
from onnx import helper

import export_test_model
import hfnet
import ort_run
import quantize

SMALL = hfnet.HfNetConfig(clusters=8, global_dim=64)
HEIGHT, WIDTH = 64, 96


def small_model(seed: int = 0) -> hfnet.HfNet:
    model = export_test_model.seeded_model(SMALL, seed)
    rng = np.random.default_rng(seed)
    images = [rng.random((1, 1, HEIGHT, WIDTH), dtype=np.float32) for _ in range(4)]
    export_test_model.calibrate_batch_norm(model, images)
    return model


def calibration_images(count: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.random((1, 1, HEIGHT, WIDTH), dtype=np.float32) for _ in range(count)]


class ArchitectureTests(unittest.TestCase):
    def test_width_075_gives_the_papers_channel_counts(self):
        encoder = hfnet.MobileNetV2Encoder(0.75)
        self.assertEqual(encoder.channels[0], 24)
        self.assertEqual(encoder.local_channels, 96)  # layer 7: 128 * 0.75
        self.assertEqual(encoder.global_channels, 240)  # layer 18: 320 * 0.75
        self.assertEqual(len(encoder.channels), 18)

    def test_forward_outputs_have_contract_shapes_and_unit_norms(self):
        model = small_model().eval()
        with torch.no_grad():
            keypoints, local, global_ = model(torch.rand(1, 1, HEIGHT, WIDTH))
        expected = hfnet.expected_output_shapes(SMALL, HEIGHT, WIDTH)
        self.assertEqual(list(keypoints.shape), expected["keypoint_scores"])
        self.assertEqual(list(local.shape), expected["local_descriptors"])
        self.assertEqual(list(global_.shape), expected["global_descriptor"])
        np.testing.assert_allclose(local.norm(dim=1).numpy(), 1.0, atol=1e-5)
        np.testing.assert_allclose(global_.norm(dim=1).numpy(), 1.0, atol=1e-5)

    def test_separable_heads_keep_the_contract_and_cost_an_eighth_of_the_full_3x3(self):
        full = hfnet.HfNet(dataclasses.replace(SMALL, separable_heads=False)).eval()
        separable = hfnet.HfNet(dataclasses.replace(SMALL, separable_heads=True)).eval()
        with torch.no_grad():
            outputs = separable(torch.rand(1, 1, HEIGHT, WIDTH))
        expected = hfnet.expected_output_shapes(SMALL, HEIGHT, WIDTH)
        self.assertEqual([list(o.shape) for o in outputs], list(expected.values()))
        count = lambda m: sum(p.numel() for p in m.keypoint_head.hidden.parameters())
        cin, hidden = full.encoder.local_channels, SMALL.detector_hidden
        # A full 3x3 conv has 9 cin x hidden weights; depthwise 3x3 + pointwise 9 cin + cin x hidden.
        self.assertEqual(count(full), 9 * cin * hidden + 2 * hidden)
        self.assertEqual(count(separable), 9 * cin + 2 * cin + cin * hidden + 2 * hidden)

    def test_netvlad_matches_the_broadcast_residual_definition(self):
        head = hfnet.NetVladHead(cin=16, clusters=4, global_dim=8).eval()
        features = torch.randn(2, 16, 3, 5)
        with torch.no_grad():
            got = head(features)
            assignment = torch.softmax(head.memberships(features).flatten(2), dim=1)  # B,K,N
            x = features.flatten(2)  # B,C,N
            residuals = x[:, None, :, :] - head.centroids[None, :, :, None]  # B,K,C,N
            vlad = (residuals * assignment[:, :, None, :]).sum(-1)
            vlad = torch.nn.functional.normalize(vlad, dim=2).flatten(1)
            vlad = torch.nn.functional.normalize(vlad, dim=1)
            expected = torch.nn.functional.normalize(
                vlad @ head.projection.weight[:, :, 0, 0].T + head.projection.bias, dim=1
            )
        np.testing.assert_allclose(got.numpy(), expected.numpy(), atol=1e-5)

    def test_input_size_that_is_not_a_multiple_of_8_is_rejected(self):
        with self.assertRaisesRegex(ValueError, "multiple of 8"):
            hfnet.check_input_size(100, 96)


class ExportTests(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scratch = tempfile.TemporaryDirectory()
        cls.root = Path(cls.scratch.name)
        cls.fp32 = cls.root / "small-fp32.onnx"
        cls.int8 = cls.root / "small-int8.onnx"
        cls.model = small_model()
        hfnet.export_onnx(cls.model, cls.fp32, HEIGHT, WIDTH)
        quantize.quantize_int8(cls.fp32, cls.int8, calibration_images())

    @classmethod
    def tearDownClass(cls):
        cls.scratch.cleanup()

    def test_fp32_export_has_contract_names_and_no_shape_ops(self):
        model = onnx.load(str(self.fp32))
        self.assertEqual([i.name for i in model.graph.input], ["image"])
        self.assertEqual([o.name for o in model.graph.output], list(hfnet.OUTPUT_NAMES))
        ops = {n.op_type for n in model.graph.node}
        self.assertNotIn("Shape", ops)
        self.assertNotIn("Gemm", ops)
        self.assertEqual([(o.domain, o.version) for o in model.opset_import], [("", 13)])

    def test_fp32_export_matches_torch(self):
        session = ort_run.make_session(self.fp32, 1, "all")
        image = calibration_images(1)[0]
        got = session.run(None, {"image": image})
        with torch.no_grad():
            expected = self.model.eval()(torch.from_numpy(image))
        for g, e in zip(got, expected):
            np.testing.assert_allclose(g, e.numpy(), atol=1e-4)

    def test_export_is_byte_identical_for_the_same_weights(self):
        again = self.root / "again.onnx"
        hfnet.export_onnx(small_model(), again, HEIGHT, WIDTH)
        self.assertEqual(again.read_bytes(), self.fp32.read_bytes())

    def test_int8_graph_is_standard_domain_qoperator_with_float_softmax(self):
        model = onnx.load(str(self.int8))
        quantize.check_int8_graph(model)
        histogram = quantize.op_histogram(model)
        self.assertGreater(histogram.get("QLinearConv", 0), 50)
        self.assertEqual(histogram.get("Clip", 0), 0)  # ReLU6 folded into the int8 ranges
        self.assertEqual(histogram.get("Softmax"), 1)
        self.assertEqual({o.domain for o in model.opset_import}, {""})

    def test_int8_weights_are_per_channel(self):
        model = onnx.load(str(self.int8))
        initializers = {i.name: i for i in model.graph.initializer}
        for conv in (n for n in model.graph.node if n.op_type == "QLinearConv"):
            weight = initializers[conv.input[3]]
            scale = onnx.numpy_helper.to_array(initializers[conv.input[4]])
            self.assertEqual(scale.shape, (weight.dims[0],), conv.name)

    def test_int8_outputs_follow_fp32(self):
        image = calibration_images(1)[0]
        fp32 = ort_run.make_session(self.fp32, 1, "all").run(None, {"image": image})
        int8 = ort_run.make_session(self.int8, 1, "all").run(None, {"image": image})
        local_cos = np.sum(fp32[1][0] * int8[1][0], axis=0)
        self.assertGreater(local_cos.mean(), 0.98)
        self.assertGreater(float(np.sum(fp32[2] * int8[2])), 0.95)


class Int8CheckTests(unittest.TestCase):
    @staticmethod
    def graph(nodes, opset_domains=("",)) -> onnx.ModelProto:
        x = helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 4])
        y = helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4])
        g = helper.make_graph(nodes, "g", [x], [y])
        return helper.make_model(
            g, opset_imports=[helper.make_opsetid(d, 1 if d else 13) for d in opset_domains]
        )

    def test_com_microsoft_ops_are_rejected(self):
        node = helper.make_node("QLinearAdd", ["x"], ["y"], domain="com.microsoft")
        with self.assertRaisesRegex(ValueError, "com.microsoft.QLinearAdd"):
            quantize.check_int8_graph(self.graph([node], ("", "com.microsoft")))

    def test_graph_without_qlinearconv_is_rejected(self):
        with self.assertRaisesRegex(ValueError, "no QLinearConv"):
            quantize.check_int8_graph(self.graph([helper.make_node("Relu", ["x"], ["y"])]))

    def test_softmax_between_dequantize_and_quantize_is_rejected(self):
        nodes = [
            helper.make_node("QLinearConv", ["x"], ["q"], name="conv"),
            helper.make_node("DequantizeLinear", ["q"], ["d"], name="dq"),
            helper.make_node("Reshape", ["d", "shape"], ["r"], name="reshape"),
            helper.make_node("Softmax", ["r"], ["s"], name="softmax"),
            helper.make_node("QuantizeLinear", ["s"], ["y"], name="q"),
        ]
        with self.assertRaisesRegex(ValueError, "Softmax softmax"):
            quantize.check_int8_graph(self.graph(nodes))


class OrtRunTests(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scratch = tempfile.TemporaryDirectory()
        cls.root = Path(cls.scratch.name)
        cls.model = cls.root / "small-fp32.onnx"
        hfnet.export_onnx(small_model(), cls.model, HEIGHT, WIDTH)

    @classmethod
    def tearDownClass(cls):
        cls.scratch.cleanup()

    def run_tool(self, *args: str) -> int:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            return ort_run.main(["--model", str(self.model), *args])

    def test_raw_input_round_trips_to_raw_outputs_and_json(self):
        image = calibration_images(1)[0]
        raw = self.root / "in.f32"
        image.astype("<f4").tofile(raw)
        out = self.root / "out"
        shape = f"1,1,{HEIGHT},{WIDTH}"
        self.assertEqual(
            self.run_tool(
                "--input", str(raw), "--shape", shape, "--out", str(out), "--repeat", "2"
            ),
            0,
        )
        report = json.loads((out / "outputs.json").read_text())
        self.assertEqual([o["name"] for o in report["outputs"]], list(hfnet.OUTPUT_NAMES))
        self.assertIn("median_ms", report)
        expected = ort_run.make_session(self.model, 1, "all").run(None, {"image": image})
        for entry, value in zip(report["outputs"], expected):
            dumped = np.fromfile(out / f"{entry['name']}.f32", dtype="<f4").reshape(entry["shape"])
            np.testing.assert_array_equal(dumped, value)

    def test_raw_input_of_the_wrong_size_is_an_error(self):
        raw = self.root / "short.f32"
        np.zeros(10, dtype="<f4").tofile(raw)
        shape = f"1,1,{HEIGHT},{WIDTH}"
        self.assertEqual(
            self.run_tool("--input", str(raw), "--shape", shape, "--out", str(self.root / "x")), 1
        )

    def test_shape_that_does_not_fit_the_model_is_an_error(self):
        raw = self.root / "other.f32"
        np.zeros(8 * 8, dtype="<f4").tofile(raw)
        self.assertEqual(
            self.run_tool("--input", str(raw), "--shape", "1,1,8,8", "--out", str(self.root / "y")),
            1,
        )


if __name__ == "__main__":
    unittest.main()
