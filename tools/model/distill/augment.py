"""Photometric augmentation of the student's input (HF-Net/SuperPoint-style), applied in a random
order per batch: additive Gaussian noise, motion blur, brightness and contrast. Each image gets
each operation with probability 0.5 and its own parameters; targets stay those of the clean image.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

PROBABILITY = 0.5
#: SuperPoint's photometric ranges, on [0, 1] pixels.
NOISE_STD_MAX = 10.0 / 255.0
MOTION_BLUR_MAX_KERNEL = 7
BRIGHTNESS_MAX = 50.0 / 255.0
CONTRAST_RANGE = (0.5, 1.5)


def _uniform(count: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return low + (high - low) * torch.rand(count, generator=generator)


def _chosen(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    return (torch.rand(images.shape[0], generator=generator) < PROBABILITY).view(-1, 1, 1, 1)


def gaussian_noise(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    std = _uniform(images.shape[0], 0.0, NOISE_STD_MAX, generator).view(-1, 1, 1, 1)
    noise = torch.randn(images.shape, generator=generator) * std
    return torch.where(_chosen(images, generator), images + noise, images)


def motion_blur(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A line kernel of odd length 3..7 at a random angle, one per image (grouped convolution)."""
    batch = images.shape[0]
    size = MOTION_BLUR_MAX_KERNEL
    centre = size // 2
    ys, xs = torch.meshgrid(torch.arange(size) - centre, torch.arange(size) - centre, indexing="ij")
    angle = _uniform(batch, 0.0, math.pi, generator).view(-1, 1, 1)
    length = (1 + 2 * torch.randint(1, centre + 1, (batch,), generator=generator)).view(-1, 1, 1)
    # Distance of each tap from the line through the centre, and its position along the line.
    across = (xs * torch.sin(angle) - ys * torch.cos(angle)).abs()
    along = (xs * torch.cos(angle) + ys * torch.sin(angle)).abs()
    kernels = ((across < 0.5) & (along <= (length - 1) / 2)).float()
    kernels = kernels / kernels.sum(dim=(1, 2), keepdim=True)
    blurred = F.conv2d(F.pad(images.transpose(0, 1), (centre,) * 4, mode="replicate"),
                       kernels.unsqueeze(1), groups=batch).transpose(0, 1)
    return torch.where(_chosen(images, generator), blurred, images)


def brightness(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    delta = _uniform(images.shape[0], -BRIGHTNESS_MAX, BRIGHTNESS_MAX, generator).view(-1, 1, 1, 1)
    return torch.where(_chosen(images, generator), images + delta, images)


def contrast(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    factor = _uniform(images.shape[0], *CONTRAST_RANGE, generator).view(-1, 1, 1, 1)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    return torch.where(_chosen(images, generator), (images - mean) * factor + mean, images)


OPERATIONS = (gaussian_noise, motion_blur, brightness, contrast)


def photometric(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """images [B, 1, H, W] in [0, 1] -> augmented copy, clamped to [0, 1] after every operation."""
    for index in torch.randperm(len(OPERATIONS), generator=generator).tolist():
        images = OPERATIONS[index](images, generator).clamp_(0.0, 1.0)
    return images
