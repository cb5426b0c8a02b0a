"""DISK's U-Net in plain PyTorch, for computing the local teacher's targets on a GPU.

The ONNX teacher (teachers/disk_teacher.py) is the definition of the targets; onnxruntime runs it
on CPU only, about a second an image at 240x320 on one core, so a GPU session would spend minutes
of its budget there. This module computes the same function from the same checkpoint with no
package but torch (kornia, which defines DISK, is not on the device machine): five 5x5
convolution stages down (2x2 average pooling between them), four up (bilinear 2x upsampling, the
skip concatenated after it), each convolution after InstanceNorm and PReLU except the first.
`distill.bundle` checks it against the ONNX teacher before it packs anything.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# The ONNX teacher's wrapper and constants: the contract's outputs come from one place.
from teachers.disk_teacher import DESCRIPTOR_DIM, DiskContract  # noqa: E402

#: Channels after each down stage and each up stage of DISK's released U-Net; the last up stage
#: gives the descriptor channels and one heatmap logit.
DOWN = (16, 32, 64, 64, 64)
UP = (64, 64, 64, DESCRIPTOR_DIM + 1)
KERNEL = 5
INSTANCE_NORM_EPS = 1e-5


class GatedConv(nn.Module):
    """InstanceNorm (no affine) -> PReLU -> 5x5 convolution, or the convolution alone."""

    def __init__(self, channels_in: int, channels_out: int, gated: bool) -> None:
        super().__init__()
        self.prelu = nn.PReLU(channels_in) if gated else None
        self.conv = nn.Conv2d(channels_in, channels_out, KERNEL, padding=KERNEL // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.prelu is not None:
            x = self.prelu(F.instance_norm(x, eps=INSTANCE_NORM_EPS))
        return self.conv(x)


class DiskUnet(nn.Module):
    """rgb [B, 3, H, W] -> [B, 129, H, W] (H, W multiples of 16)."""

    def __init__(self) -> None:
        super().__init__()
        channels = (3, *DOWN)
        self.down = nn.ModuleList(
            GatedConv(channels[i], channels[i + 1], gated=i > 0) for i in range(len(DOWN)))
        bottom = (DOWN[-1], *UP)
        skips = DOWN[-2::-1]
        self.up = nn.ModuleList(
            GatedConv(bottom[i] + skips[i], UP[i], gated=True) for i in range(len(UP)))

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        skips = []
        x = rgb
        for index, stage in enumerate(self.down):
            x = stage(x if index == 0 else F.avg_pool2d(x, 2))
            skips.append(x)
        for stage, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip], dim=1))
        return x


def checkpoint_key(own: str) -> str:
    """Our parameter name -> the released checkpoint's ('extractor' entry)."""
    parts = own.split(".")
    path, index, layer, tensor = parts
    position = {"prelu": "1", "conv": "3"}[layer]
    if path == "down":
        return f"unet.path_down.{index}.1.{position}.{tensor}"
    return f"unet.path_up.{index}.conv.{position}.{tensor}"


def load(extractor_state: dict[str, torch.Tensor]) -> DiskUnet:
    """The U-Net with DISK's released weights, every tensor of the checkpoint used once."""
    model = DiskUnet()
    own = model.state_dict()
    mapped = {name: extractor_state[checkpoint_key(name)] for name in own}
    unused = set(extractor_state) - {checkpoint_key(name) for name in own}
    if unused:
        raise KeyError(f"DISK checkpoint tensors this network does not use: {sorted(unused)}")
    model.load_state_dict(mapped, strict=True)
    return model.eval()


def teacher(extractor_state: dict[str, torch.Tensor]) -> DiskContract:
    """The ONNX teacher's function in PyTorch: gray [B, 1, H, W] in [0, 1] -> (scores
    [B, 1, H, W], unit descriptors [B, 128, H, W]), from the released checkpoint."""
    return DiskContract(load(extractor_state)).eval()
