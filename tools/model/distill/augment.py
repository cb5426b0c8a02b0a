"""Photometric augmentation of the student's input, targets staying those of the clean image.

First a sensor in low light (a quarter of the images): what a camera records at night without a
long exposure, then brightened as the runtime brightens every frame. Then HF-Net/SuperPoint's
operations in a random order per batch: additive Gaussian noise, motion blur, brightness and
contrast, each with probability 0.5 and its own parameters per image.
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
#: The low-light sensor: the share of images it darkens, and the ranges its parameters are drawn
#: from per image (exposure and full well log-uniform). They bracket `hfmap eval`'s dark
#: condition (tools/hfmap/src/eval/dark.rs: exposure 0.06, full well 6,000 e-, read noise 3 e-,
#: blur 0.7 px), so the student learns the condition's family, not its one point.
LOW_LIGHT_PROBABILITY = 0.25
LOW_LIGHT_GAMMA = 2.2
LOW_LIGHT_EXPOSURE = (0.02, 0.3)
LOW_LIGHT_FULL_WELL_E = (3000.0, 12000.0)
LOW_LIGHT_READ_NOISE_E = (1.0, 5.0)
LOW_LIGHT_BLUR_SIGMA = (0.3, 1.0)
#: The runtime's exposure normalisation (crates/hfloc-net/src/preprocess.rs, normalize_exposure,
#: with the default target): the 99th percentile brought to 0.55 by a gain in [1, 8].
EXPOSURE_TARGET = 0.55
EXPOSURE_PERCENTILE = 0.99
EXPOSURE_MAX_GAIN = 8.0


# Every draw is made on the generator's device, so a CUDA generator augments a batch on the GPU
# and a CPU generator draws exactly the numbers it always drew.
def _uniform(count: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return low + (high - low) * torch.rand(count, generator=generator, device=generator.device)


def _normal(shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
    return torch.randn(shape, generator=generator, device=generator.device)


def _chosen(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    return (_uniform(images.shape[0], 0.0, 1.0, generator) < PROBABILITY).view(-1, 1, 1, 1)


def gaussian_noise(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    std = _uniform(images.shape[0], 0.0, NOISE_STD_MAX, generator).view(-1, 1, 1, 1)
    noise = _normal(images.shape, generator) * std
    return torch.where(_chosen(images, generator), images + noise, images)


def motion_blur(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A line kernel of odd length 3..7 at a random angle, one per image (grouped convolution)."""
    batch = images.shape[0]
    size = MOTION_BLUR_MAX_KERNEL
    centre = size // 2
    taps = torch.arange(size, device=images.device) - centre
    ys, xs = torch.meshgrid(taps, taps, indexing="ij")
    angle = _uniform(batch, 0.0, math.pi, generator).view(-1, 1, 1)
    length = (1 + 2 * torch.randint(1, centre + 1, (batch,), generator=generator,
                                    device=generator.device)).view(-1, 1, 1)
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


def _log_uniform(count: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return torch.exp(_uniform(count, math.log(low), math.log(high), generator))


def gaussian_blur(images: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """A separable Gaussian of standard deviation sigma[i] on image i (5 taps, replicated border)."""
    batch = images.shape[0]
    taps = torch.arange(-2, 3, dtype=images.dtype, device=images.device)
    kernels = torch.exp(-0.5 * (taps.view(1, -1) / sigma.view(-1, 1)) ** 2)
    kernels = kernels / kernels.sum(dim=1, keepdim=True)
    x = F.pad(images.transpose(0, 1), (2, 2, 2, 2), mode="replicate")
    x = F.conv2d(x, kernels.view(batch, 1, 1, 5), groups=batch)
    x = F.conv2d(x, kernels.view(batch, 1, 5, 1), groups=batch)
    return x.transpose(0, 1)


def normalize_exposure(images: torch.Tensor) -> torch.Tensor:
    """The runtime's exposure normalisation, per image (see EXPOSURE_TARGET)."""
    level = torch.quantile(images.flatten(1), EXPOSURE_PERCENTILE, dim=1).clamp(min=1.0 / 255.0)
    gain = (EXPOSURE_TARGET / level).clamp(1.0, EXPOSURE_MAX_GAIN).view(-1, 1, 1, 1)
    return (images * gain).clamp(max=1.0)


def low_light(images: torch.Tensor, generator: torch.Generator,
              share: float = LOW_LIGHT_PROBABILITY) -> torch.Tensor:
    """A sensor at night, on `share` of the images: the display-gamma
    frame linearised, blurred by the optics, scaled by a short exposure, counted in electrons with
    shot noise (Gaussian with variance equal to the signal, the Poisson law's large-count limit)
    and read noise, re-encoded to 8 bits, then brightened as the runtime brightens it."""
    batch = images.shape[0]
    linear = gaussian_blur(images.pow(LOW_LIGHT_GAMMA), _uniform(batch, *LOW_LIGHT_BLUR_SIGMA, generator))
    exposure = _log_uniform(batch, *LOW_LIGHT_EXPOSURE, generator).view(-1, 1, 1, 1)
    full_well = _log_uniform(batch, *LOW_LIGHT_FULL_WELL_E, generator).view(-1, 1, 1, 1)
    read_noise = _uniform(batch, *LOW_LIGHT_READ_NOISE_E, generator).view(-1, 1, 1, 1)
    signal = linear.clamp(min=0.0) * exposure * full_well
    noise = _normal(images.shape, generator) * torch.sqrt(signal + read_noise**2)
    recorded = ((signal + noise) / full_well).clamp(0.0, 1.0)
    frame = torch.round(255.0 * recorded.pow(1.0 / LOW_LIGHT_GAMMA)) / 255.0
    chosen = _uniform(batch, 0.0, 1.0, generator) < share
    return torch.where(chosen.view(-1, 1, 1, 1), normalize_exposure(frame), images)


OPERATIONS = (gaussian_noise, motion_blur, brightness, contrast)


def photometric(images: torch.Tensor, generator: torch.Generator,
                low_light_share: float = LOW_LIGHT_PROBABILITY) -> torch.Tensor:
    """images [B, 1, H, W] in [0, 1] -> augmented copy, clamped to [0, 1] after every operation."""
    if low_light_share > 0:
        images = low_light(images, generator, low_light_share)
    for index in torch.randperm(len(OPERATIONS), generator=generator, device=generator.device).tolist():
        images = OPERATIONS[index](images, generator).clamp_(0.0, 1.0)
    return images
