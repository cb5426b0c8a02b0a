"""HF-Net (Sarlin et al., CVPR 2019) in PyTorch, laid out as the original ethz-asl/hfnet model.

One MobileNetV2 encoder feeds three heads:
  * after layer 7 (stride 8): a SuperPoint-style keypoint head (65 cell logits) and a dense
    descriptor head (D dims, L2-normalised over channels);
  * after layer 18 (stride 32): NetVLAD (K clusters, intra-normalisation then L2) followed by a
    learned linear projection to G dims and a last L2 normalisation.

The encoder follows hfnet's ``MOBILENET_DEF``, which differs from stock MobileNetV2 in layers 6-7
(64 and 128 channels instead of 32 and 32) so the local heads get a richer stride-8 feature map.
Channel counts use TF-slim's depth-multiplier rounding, so width 0.75 gives the paper's network.

Everything is written with plain ONNX-exportable ops and no Shape ops: the file declares its
export size, the runtime (tract) fixes the size it runs at when it loads the graph (NetVLAD's
reshapes leave the cell count as -1 for that), and NMS/top-k/sampling happen in Rust.
"""

from __future__ import annotations

import dataclasses
import io
import warnings
from pathlib import Path
from typing import Dict, List, Tuple

import torch
from torch import nn

#: Output names of the model contract (crates/hfloc-net/README.md), in forward() order.
OUTPUT_NAMES = ("keypoint_scores", "local_descriptors", "global_descriptor")
INPUT_NAME = "image"
#: Stride of the local heads: the contract's keypoint_scores are [1, 65, H/8, W/8].
LOCAL_STRIDE = 8
#: Stride of the encoder at layer 18; the input need not be a multiple of it (convs round up).
GLOBAL_STRIDE = 32
#: Opset 13 exports cleanly from torch 1.13, has per-axis DequantizeLinear (needed by per-channel
#: int8 weights) and is well inside what tract 0.23 reads.
DEFAULT_OPSET = 13
#: TF-slim's batch-norm epsilon, as in the original model.
BN_EPS = 1e-3
#: Added under the square root of every L2 normalisation so an all-zero vector stays finite.
NORM_EPS = 1e-12

# hfnet's MOBILENET_DEF after the stem: (expansion factor, output channels, stride) for layers
# 2..18. Layer 7 is where the local heads branch off, layer 18 feeds the global head.
_INVERTED_RESIDUAL_SPEC: Tuple[Tuple[int, int, int], ...] = (
    (1, 16, 1),  # layer 2
    (6, 24, 2),  # layer 3
    (6, 24, 1),  # layer 4
    (6, 32, 2),  # layer 5
    (6, 64, 1),  # layer 6
    (6, 128, 1),  # layer 7: local branch (stride 8)
    (6, 64, 2),  # layer 8
    (6, 64, 1),  # layer 9
    (6, 64, 1),  # layer 10
    (6, 64, 1),  # layer 11
    (6, 96, 1),  # layer 12
    (6, 96, 1),  # layer 13
    (6, 96, 1),  # layer 14
    (6, 160, 2),  # layer 15
    (6, 160, 1),  # layer 16
    (6, 160, 1),  # layer 17
    (6, 320, 1),  # layer 18: global branch (stride 32)
)
_STEM_CHANNELS = 32
_LOCAL_LAYER = 7
_GLOBAL_LAYER = 18


@dataclasses.dataclass(frozen=True)
class HfNetConfig:
    """Architecture hyper-parameters. Defaults are the paper's HF-Net with a DISK-sized descriptor."""

    #: MobileNetV2 depth multiplier (0.75 in the paper).
    width: float = 0.75
    #: Local descriptor dimension D (128 = DISK, the teacher; SuperPoint would be 256).
    descriptor_dim: int = 128
    #: Hidden channels of the keypoint head's 3x3 conv (128 in hfnet).
    detector_hidden: int = 128
    #: NetVLAD clusters K (32 in hfnet's distillation config).
    clusters: int = 32
    #: Global descriptor dimension G after the learned projection (4096 in the paper).
    global_dim: int = 4096
    #: Each local head's 3x3 conv as a depthwise 3x3 + pointwise 1x1 pair (MobileNet's separable
    #: conv) instead of a full 3x3: 8x fewer multiply-adds in the heads, which are 35 % of the
    #: network at width 1.0 (BENCHMARKS.md, "Settling the network").
    separable_heads: bool = False

    def validate(self) -> None:
        if not 0.1 <= self.width <= 2.0:
            raise ValueError(f"width multiplier {self.width} is outside [0.1, 2.0]")
        for name in ("descriptor_dim", "detector_hidden", "clusters", "global_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")


def make_divisible(value: float, divisor: int = 8, min_value: int | None = None) -> int:
    """TF-slim's channel rounding for depth multipliers (never rounds down by more than 10 %)."""
    floor = divisor if min_value is None else min_value
    rounded = max(floor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


def l2_normalize(x: torch.Tensor, dim: int) -> torch.Tensor:
    """x / sqrt(sum(x^2) + eps) along dim: Mul, ReduceSum, Add, Sqrt, Div in ONNX (all tract-safe)."""
    return x / torch.sqrt(torch.sum(x * x, dim=dim, keepdim=True) + NORM_EPS)


class ConvBnRelu6(nn.Sequential):
    """Conv (no bias) + BatchNorm + ReLU6, slim's default conv in MobileNetV2; BN folds at export."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout, eps=BN_EPS),
            nn.ReLU6(),
        )


class InvertedResidual(nn.Module):
    """MobileNetV2 expanded conv: 1x1 expand, 3x3 depthwise, linear 1x1 projection, residual."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int) -> None:
        super().__init__()
        # slim's expand_input_by_factor; factor 1 keeps the input depth and skips the 1x1 expand.
        hidden = cin if expansion == 1 else make_divisible(cin * expansion)
        layers: List[nn.Module] = []
        if hidden > cin:
            layers.append(ConvBnRelu6(cin, hidden, 1))
        layers += [
            ConvBnRelu6(hidden, hidden, 3, stride, groups=hidden),
            nn.Conv2d(hidden, cout, 1, bias=False),
            nn.BatchNorm2d(cout, eps=BN_EPS),
        ]
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.residual else y


class MobileNetV2Encoder(nn.Module):
    """Grayscale MobileNetV2 up to layer 18, returning the layer-7 and layer-18 feature maps."""

    def __init__(self, width: float) -> None:
        super().__init__()
        stem = make_divisible(_STEM_CHANNELS * width)
        # layer 1: the stem takes the single grayscale channel directly.
        layers: List[nn.Module] = [ConvBnRelu6(1, stem, 3, stride=2)]
        cin = stem
        self.channels: List[int] = [stem]
        for expansion, channels, stride in _INVERTED_RESIDUAL_SPEC:
            cout = make_divisible(channels * width)
            layers.append(InvertedResidual(cin, cout, stride, expansion))
            self.channels.append(cout)
            cin = cout
        self.layers = nn.ModuleList(layers)
        self.local_channels = self.channels[_LOCAL_LAYER - 1]
        self.global_channels = self.channels[_GLOBAL_LAYER - 1]

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        local_features = x
        for index, layer in enumerate(self.layers, start=1):
            x = layer(x)
            if index == _LOCAL_LAYER:
                local_features = x
        return local_features, x


def head_conv(cin: int, cout: int, separable: bool) -> nn.Module:
    """A local head's 3x3 conv-BN-ReLU6, full or depthwise-separable (see HfNetConfig)."""
    if not separable:
        return ConvBnRelu6(cin, cout, 3)
    return nn.Sequential(ConvBnRelu6(cin, cin, 3, groups=cin), ConvBnRelu6(cin, cout, 1))


class KeypointHead(nn.Module):
    """SuperPoint detector head: 3x3 conv-BN-ReLU6 then 1x1 conv to 64 cells + dustbin (logits)."""

    def __init__(self, cin: int, hidden: int, separable: bool = False) -> None:
        super().__init__()
        self.hidden = head_conv(cin, hidden, separable)
        self.logits = nn.Conv2d(hidden, LOCAL_STRIDE * LOCAL_STRIDE + 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Softmax, dustbin removal and depth-to-space are left to the runtime (cheaper in Rust).
        return self.logits(self.hidden(x))


class DescriptorHead(nn.Module):
    """Dense local descriptors: 3x3 conv-BN-ReLU6 then a linear 1x1 conv, L2-normalised over D."""

    def __init__(self, cin: int, dim: int, separable: bool = False) -> None:
        super().__init__()
        self.hidden = head_conv(cin, dim, separable)
        self.project = nn.Conv2d(dim, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return l2_normalize(self.project(self.hidden(x)), dim=1)


class NetVladHead(nn.Module):
    """NetVLAD with intra-normalisation, then a learned projection to G dims (hfnet's global head).

    The aggregation is two MatMuls on [N, K, HW] soft-assignments instead of hfnet's broadcast
    [N, H, W, K, C] residual tensor: the same sum, far less memory, and only standard ONNX ops.
    """

    def __init__(self, cin: int, clusters: int, global_dim: int) -> None:
        super().__init__()
        self.clusters = clusters
        self.channels = cin
        self.memberships = nn.Sequential(
            nn.Conv2d(cin, clusters, 1, bias=False), nn.BatchNorm2d(clusters, eps=BN_EPS)
        )
        self.centroids = nn.Parameter(torch.empty(clusters, cin))
        nn.init.xavier_uniform_(self.centroids)
        # The learned linear projection K*C -> G, as a 1x1 conv on a 1x1 map: the same affine map,
        # but it exports as Conv, which int8-quantises to a standard-domain per-channel QLinearConv
        # (a Linear would export as Gemm, which onnxruntime quantises to com.microsoft QGemm).
        self.projection = nn.Conv2d(clusters * cin, global_dim, 1)
        nn.init.xavier_uniform_(self.projection.weight)
        nn.init.zeros_(self.projection.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        # Static sizes as Python ints so the exported graph has constant Reshapes, no Shape ops;
        # the cell count is -1, so a model exported at one size also runs at another one.
        batch, channels = (int(d) for d in features.shape[:2])
        logits = self.memberships(features).reshape(batch, self.clusters, -1)
        assignment = torch.softmax(logits, dim=1)  # over clusters; stays float in int8 models
        flat = features.reshape(batch, channels, -1)
        # sum_i a_k(x_i) (x_i - c_k) = (A X^T)_k - (sum_i a_k(x_i)) c_k
        weighted_sum = torch.matmul(assignment, flat.transpose(1, 2))  # [B, K, C]
        mass = torch.sum(assignment, dim=2, keepdim=True)  # [B, K, 1]
        vlad = weighted_sum - mass * self.centroids
        vlad = l2_normalize(vlad, dim=2)  # intra-normalisation
        vlad = l2_normalize(vlad.reshape(batch, self.clusters * channels, 1, 1), dim=1)
        projected = self.projection(vlad).reshape(batch, self.projection.out_channels)
        return l2_normalize(projected, dim=1)


class HfNet(nn.Module):
    """HF-Net: image [B, 1, H, W] in [0, 1] -> (keypoint logits, local descriptors, global descriptor)."""

    def __init__(self, config: HfNetConfig = HfNetConfig()) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.encoder = MobileNetV2Encoder(config.width)
        self.keypoint_head = KeypointHead(
            self.encoder.local_channels, config.detector_hidden, config.separable_heads
        )
        self.descriptor_head = DescriptorHead(
            self.encoder.local_channels, config.descriptor_dim, config.separable_heads
        )
        self.global_head = NetVladHead(
            self.encoder.global_channels, config.clusters, config.global_dim
        )

    def forward(self, image: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # hfnet maps pixels to [-1, 1] ((x - 128) / 128); the contract feeds [0, 1].
        x = (image - 0.5) * 2.0
        local_features, global_features = self.encoder(x)
        keypoint_scores = self.keypoint_head(local_features)
        local_descriptors = self.descriptor_head(local_features)
        global_descriptor = self.global_head(global_features)
        return keypoint_scores, local_descriptors, global_descriptor


def check_input_size(height: int, width: int) -> None:
    """The contract fixes H and W at load time as multiples of the local stride."""
    for name, value in (("height", height), ("width", width)):
        if value < GLOBAL_STRIDE or value % LOCAL_STRIDE != 0:
            raise ValueError(
                f"input {name} {value} must be a multiple of {LOCAL_STRIDE} and at least {GLOBAL_STRIDE}"
            )


def expected_output_shapes(config: HfNetConfig, height: int, width: int) -> Dict[str, List[int]]:
    """Output shapes the model contract requires for a fixed H x W input."""
    cells = [height // LOCAL_STRIDE, width // LOCAL_STRIDE]
    return {
        "keypoint_scores": [1, LOCAL_STRIDE * LOCAL_STRIDE + 1, *cells],
        "local_descriptors": [1, config.descriptor_dim, *cells],
        "global_descriptor": [1, config.global_dim],
    }


def export_onnx(
    model: HfNet,
    path: Path,
    height: int,
    width: int,
    opset: int = DEFAULT_OPSET,
    metadata: Dict[str, str] | None = None,
) -> None:
    """Exports model (eval mode, BN folded) to ONNX with the contract's names and a fixed input size."""
    import onnx  # imported here so hfnet.py itself only needs torch (e.g. for training)

    check_input_size(height, width)
    if not 13 <= opset <= 17:
        raise ValueError(
            f"opset {opset} is outside 13..17 (torch 1.13 exports up to 17; per-axis int8 needs 13)"
        )
    model = model.eval()
    dummy = torch.zeros(1, 1, height, width)
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # The int() sizes in NetVladHead are deliberate: the export is for one fixed size.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(
            model,
            (dummy,),
            buffer,
            input_names=[INPUT_NAME],
            output_names=list(OUTPUT_NAMES),
            opset_version=opset,
            do_constant_folding=True,
            training=torch.onnx.TrainingMode.EVAL,
        )
    proto = onnx.load_from_string(buffer.getvalue())
    # torch stamps its own version into producer_version; keep the file a function of the weights.
    proto.producer_name = "hfloc tools/model"
    proto.producer_version = ""
    config = model.config
    props = {
        "hfloc.architecture": "hfnet",
        "hfloc.width": f"{config.width}",
        "hfloc.descriptor_dim": str(config.descriptor_dim),
        "hfloc.clusters": str(config.clusters),
        "hfloc.global_dim": str(config.global_dim),
        "hfloc.input_size": f"{height}x{width}",
        **(metadata or {}),
    }
    del proto.metadata_props[:]
    for key, value in sorted(props.items()):
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto, full_check=True)
    _check_contract_shapes(proto, expected_output_shapes(config, height, width), height, width)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(path))


def _check_contract_shapes(proto, expected: Dict[str, List[int]], height: int, width: int) -> None:
    def dims(value_info) -> List[int]:
        return [d.dim_value for d in value_info.type.tensor_type.shape.dim]

    inputs = {i.name: dims(i) for i in proto.graph.input}
    if inputs != {INPUT_NAME: [1, 1, height, width]}:
        raise RuntimeError(
            f"exported inputs {inputs} differ from {{'image': [1, 1, {height}, {width}]}}"
        )
    outputs = {o.name: dims(o) for o in proto.graph.output}
    if outputs != expected:
        raise RuntimeError(f"exported outputs {outputs} differ from the contract's {expected}")
