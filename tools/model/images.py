"""Image loading shared by the model tools: grayscale, bilinear resize, [0, 1] float32 NCHW."""

from __future__ import annotations

from pathlib import Path
from typing import List

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm")


def load_gray(path: Path, height: int, width: int) -> np.ndarray:
    """Returns the image as a [1, 1, height, width] float32 tensor in [0, 1].

    Grayscale is Pillow's ITU-R 601 luma; the resize is plain bilinear with half-pixel centres
    (align_corners=False, no antialiasing), the convention most Rust resizers follow.
    """
    import torch
    from PIL import Image
    from torch.nn import functional as F

    try:
        with Image.open(path) as image:
            gray = np.asarray(image.convert("L"), dtype=np.float32) / 255.0
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot read image {path}: {error}") from error
    tensor = torch.from_numpy(gray)[None, None]
    if gray.shape != (height, width):
        tensor = F.interpolate(tensor, size=(height, width), mode="bilinear", align_corners=False)
    return tensor.clamp_(0.0, 1.0).numpy().astype(np.float32, copy=False)


def pick_images(root: Path, count: int) -> List[Path]:
    """Deterministically picks count images spread evenly over root's sorted image files."""
    if not root.is_dir():
        raise ValueError(f"image folder {root} does not exist")
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if len(files) < count:
        raise ValueError(f"image folder {root} holds {len(files)} images, {count} needed")
    step = len(files) / count
    return [files[int(i * step)] for i in range(count)]
