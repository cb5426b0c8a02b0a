"""Cache the teachers' distillation targets for every trainpool image, once.

For each image this writes one ``.npz`` (atomically: temporary file, then rename) holding

* ``image``     uint8 [H, W]          the clean grayscale student input (centre crop to 4:3, resized);
* ``keypoints`` float16 [65, H/8, W/8] DISK's soft keypoint probabilities per 8x8 cell + dustbin;
* ``local``     float16 [128, H/8, W/8] DISK's dense descriptors pooled to the student's stride;
* ``global``    float32 [512]          the global teacher's descriptor.

Keypoint targets follow DISK's own probabilistic detector (Tyszkiewicz et al. 2020, Sec. 3.1): the
heatmap is cut into 8x8 cells, a pixel is proposed with the softmax of the cell's logits and accepted
with the sigmoid of its logit. So P(pixel k) = softmax(l)_k * sigmoid(l_k / T) and the dustbin gets
the rest, which is exactly the 65-way cell distribution of a SuperPoint-style head. The acceptance
uses DISK's exported temperature (T = 16): raw logits reach +135, where a plain sigmoid ties
thousands of cells at 1.0 and the student could not learn which keypoints are best.

Local descriptors are averaged over each 8x8 cell and re-normalised: the cell's centre is where the
runtime samples the student's stride-8 map, and the mean is a steadier target than one pixel.

A rerun skips images whose file exists, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import sys
import time

import numpy as np
from PIL import Image

REPO_ROOT = pathlib.Path(__file__).resolve().parents[3]
TRAINPOOL_DIR = (REPO_ROOT / ".." / "shared" / "trainpool").resolve()
TEACHER_DIR = REPO_ROOT / "build" / "models" / "teachers"
CACHE_ROOT = REPO_ROOT / "build" / "cache" / "distill"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
#: The landmark proxy the global teacher was designed on: held out here too, as validation.
VALIDATION_FOLDERS = ("wxbs_evd", "imc_sacre_coeur", "roma_assets", "opensfm_berlin_lund")
CELL = 8
#: disk_teacher.SCORE_TEMPERATURE: keypoint_scores = sigmoid(logit / 16).
DISK_TEMPERATURE = 16.0
ASPECT = 4.0 / 3.0


class TargetError(RuntimeError):
    """A target cannot be computed; the message names the file or model at fault."""


def pool_images(root: pathlib.Path = TRAINPOOL_DIR) -> list[pathlib.Path]:
    if not root.is_dir():
        raise TargetError(f"training pool {root} is missing")
    paths = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise TargetError(f"training pool {root} holds no images")
    return paths


def is_validation(path: pathlib.Path, root: pathlib.Path = TRAINPOOL_DIR) -> bool:
    return path.relative_to(root).parts[0] in VALIDATION_FOLDERS


def crop_resize(path: pathlib.Path, height: int, width: int) -> np.ndarray:
    """Grayscale uint8 [height, width]: the largest centred 4:3 crop, resized (antialiased)."""
    try:
        with Image.open(path) as image:
            gray = image.convert("L")
    except (OSError, ValueError) as error:
        raise TargetError(f"cannot read image {path}: {error}") from error
    w, h = gray.size
    if w / h > ASPECT:
        crop_w, crop_h = round(h * ASPECT), h
    else:
        crop_w, crop_h = w, round(w / ASPECT)
    left, top = (w - crop_w) // 2, (h - crop_h) // 2
    gray = gray.crop((left, top, left + crop_w, top + crop_h))
    return np.asarray(gray.resize((width, height), Image.BILINEAR), dtype=np.uint8)


def cell_distribution(scores: np.ndarray) -> np.ndarray:
    """DISK scores sigmoid(l/T) [H, W] -> float32 [65, H/8, W/8] cell probabilities with dustbin."""
    height, width = scores.shape
    s = np.clip(scores.astype(np.float64), 1e-30, 1.0 - 1e-12)
    logits = DISK_TEMPERATURE * (np.log(s) - np.log1p(-s))
    cells = logits.reshape(height // CELL, CELL, width // CELL, CELL).transpose(1, 3, 0, 2)
    cells = cells.reshape(CELL * CELL, height // CELL, width // CELL)
    proposal = np.exp(cells - cells.max(axis=0, keepdims=True))
    proposal /= proposal.sum(axis=0, keepdims=True)
    accept = s.reshape(height // CELL, CELL, width // CELL, CELL).transpose(1, 3, 0, 2)
    accept = accept.reshape(CELL * CELL, height // CELL, width // CELL)
    pixels = proposal * accept
    dustbin = np.clip(1.0 - pixels.sum(axis=0, keepdims=True), 0.0, 1.0)
    return np.concatenate([pixels, dustbin], axis=0).astype(np.float32)


def pooled_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """[D, H, W] unit descriptors -> [D, H/8, W/8]: the mean of each cell, L2-normalised."""
    dim, height, width = descriptors.shape
    pooled = descriptors.reshape(dim, height // CELL, CELL, width // CELL, CELL).mean(axis=(2, 4))
    norm = np.sqrt(np.sum(pooled * pooled, axis=0, keepdims=True)) + 1e-12
    return (pooled / norm).astype(np.float32)


def target_name(path: pathlib.Path, root: pathlib.Path = TRAINPOOL_DIR) -> str:
    relative = str(path.relative_to(root))
    return hashlib.sha1(relative.encode()).hexdigest()[:16] + ".npz"


def session(path: pathlib.Path, threads: int):
    import onnxruntime as ort

    if not path.is_file():
        raise TargetError(f"teacher {path} is missing: run tools/model/teachers/build_teachers.sh")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--limit", type=int, default=0, help="only the first N images (0: all)")
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)
    if args.height % CELL or args.width % (2 * CELL):
        raise TargetError(f"input {args.height}x{args.width} must be a multiple of 8 (and 16 in width)")
    disk_path = TEACHER_DIR / f"disk-{args.height}x{args.width}.onnx"
    global_path = TEACHER_DIR / "global-480x640.onnx"
    out = args.out or CACHE_ROOT / f"targets-{args.height}x{args.width}"
    out.mkdir(parents=True, exist_ok=True)
    disk = session(disk_path, args.threads)
    global_model = session(global_path, args.threads)

    images = pool_images()
    if args.limit:
        images = images[: args.limit]
    index = []
    started = time.time()
    done = 0
    for number, path in enumerate(images):
        name = target_name(path)
        index.append({"file": name, "image": str(path.relative_to(TRAINPOOL_DIR)),
                      "split": "validation" if is_validation(path) else "train"})
        target = out / name
        if target.is_file():
            continue
        image = crop_resize(path, args.height, args.width)
        student_input = (image.astype(np.float32) / 255.0)[None, None]
        scores, descriptors = disk.run(["keypoint_scores", "local_descriptors"], {"image": student_input})
        large = crop_resize(path, 480, 640).astype(np.float32)[None, None] / 255.0
        (global_descriptor,) = global_model.run(["global_descriptor"], {"image": large})
        temporary = target.with_suffix(".tmp.npz")
        np.savez(temporary, image=image,
                 keypoints=cell_distribution(scores[0, 0]).astype(np.float16),
                 local=pooled_descriptors(descriptors[0]).astype(np.float16),
                 **{"global": global_descriptor[0].astype(np.float32)})
        os.replace(temporary, target)
        done += 1
        if done % 50 == 0:
            rate = (time.time() - started) / done
            print(f"{number + 1}/{len(images)} images, {rate:.2f} s each", flush=True)
    manifest = {"height": args.height, "width": args.width, "disk": disk_path.name,
                "global": global_path.name, "disk_temperature": DISK_TEMPERATURE, "images": index}
    temporary = out / "index.json.tmp"
    temporary.write_text(json.dumps(manifest, indent=1))
    os.replace(temporary, out / "index.json")
    print(f"{len(images)} targets in {out} ({done} computed, {time.time() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except TargetError as error:
        print(f"distill.targets: error: {error}", file=sys.stderr)
        sys.exit(1)
