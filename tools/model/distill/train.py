"""Multi-task distillation of the HF-Net student from cached teacher targets (HF-Net, Sec. 4).

    L = exp(-w1) |g_s - g_t|^2 + exp(-w2) |d_s - d_t|^2 + 2 exp(-w3) CE(p_s, p_t) + w1 + w2 + w3

g: global descriptors, d: dense local descriptors (mean over the stride-8 cells), p: the 65-way cell
keypoint distributions; w1..w3 are learned (Kendall et al.'s homoscedastic uncertainty, with
w = log sigma^2). The student sees photometrically augmented images, the targets come from the
clean ones (distill/targets.py caches them).

Checkpoints are written atomically every --checkpoint-every steps and a rerun resumes from the last
one; --max-minutes stops cleanly (checkpoint first), so a long run can be done in pieces. Every
checkpoint rewrites log.csv (train and validation losses, the three weights) and losses.png.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from typing import Dict, List

import numpy as np
import torch
from torch.nn import functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from distill.augment import photometric  # noqa: E402
from distill.augment import LOW_LIGHT_PROBABILITY  # noqa: E402
from distill.student import STUDENTS, build_student  # noqa: E402
from distill.targets import CACHE_ROOT  # noqa: E402

LOSS_NAMES = ("global", "local", "keypoints")
#: The shipped student's validation losses at its last step (MODEL.md, "Training"): the scale each
#: head's validation loss is measured on when the run keeps its best weights, so no head's units
#: outweigh another's and 3.0 means "as good as the shipped student".
SHIPPED_VALIDATION = {"global": 1.495, "local": 0.373, "keypoints": 1.385}


class TrainError(RuntimeError):
    """Training cannot start or go on; the message names the input at fault."""


class Targets:
    """Every cached target of one split, in memory (about 0.55 MB per image)."""

    def __init__(self, root: pathlib.Path, split: str, device: torch.device = torch.device("cpu")) -> None:
        index_path = root / "index.json"
        if not index_path.is_file():
            raise TrainError(f"{index_path} is missing: run python -m distill.targets first")
        index = json.loads(index_path.read_text())
        entries = [e for e in index["images"] if e["split"] == split]
        if not entries:
            raise TrainError(f"{index_path} lists no {split} images")
        images, keypoints, local, global_ = [], [], [], []
        for entry in entries:
            path = root / entry["file"]
            try:
                with np.load(path) as data:
                    images.append(data["image"])
                    keypoints.append(data["keypoints"])
                    local.append(data["local"])
                    global_.append(data["global"])
            except (OSError, KeyError, ValueError) as error:
                raise TrainError(f"target {path} ({entry['image']}) is unreadable: {error}") from error
        self.names = [e["image"] for e in entries]
        self.device = device
        self.images = torch.from_numpy(np.stack(images)).to(device)
        self.keypoints = torch.from_numpy(np.stack(keypoints)).to(device)
        self.local = torch.from_numpy(np.stack(local)).to(device)
        self.global_ = torch.from_numpy(np.stack(global_)).to(device)

    def __len__(self) -> int:
        return len(self.names)

    def batch(self, indices: torch.Tensor) -> Dict[str, torch.Tensor]:
        return {
            "image": self.images[indices].float().div_(255.0).unsqueeze(1),
            "keypoints": self.keypoints[indices].float(),
            "local": self.local[indices].float(),
            "global": self.global_[indices],
        }


def task_losses(outputs, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """The three per-task losses, each averaged over the batch (and over cells for local ones)."""
    logits, local, global_ = outputs
    global_loss = ((global_ - batch["global"]) ** 2).sum(dim=1).mean()
    local_loss = ((local - batch["local"]) ** 2).sum(dim=1).mean()
    keypoint_loss = -(batch["keypoints"] * F.log_softmax(logits, dim=1)).sum(dim=1).mean()
    return {"global": global_loss, "local": local_loss, "keypoints": keypoint_loss}


def kendall_total(losses: Dict[str, torch.Tensor], weights: torch.Tensor) -> torch.Tensor:
    """HF-Net's equation: regression terms exp(-w) L + w, the classification term 2 exp(-w) L + w."""
    w_global, w_local, w_keypoints = weights
    return (
        torch.exp(-w_global) * losses["global"]
        + torch.exp(-w_local) * losses["local"]
        + 2.0 * torch.exp(-w_keypoints) * losses["keypoints"]
        + weights.sum()
    )


@torch.no_grad()
def validate(model, data: Targets, batch_size: int, bf16: bool = False) -> Dict[str, float]:
    model.eval()
    sums = {name: 0.0 for name in LOSS_NAMES}
    for start in range(0, len(data), batch_size):
        indices = torch.arange(start, min(start + batch_size, len(data)), device=data.device)
        batch = data.batch(indices)
        with autocast(data.device, bf16):
            outputs = model(batch["image"])
        losses = task_losses([o.float() for o in outputs], batch)
        for name in LOSS_NAMES:
            sums[name] += losses[name].item() * len(indices)
    model.train()
    return {name: value / len(data) for name, value in sums.items()}


def learning_rate(step: int, total: int, peak: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 1 % of the peak over the steps after it."""
    return scheduled_rate(step, (step - warmup) / max(1, total - warmup), peak, warmup)


def scheduled_rate(step: int, progress: float, peak: float, warmup: int) -> float:
    """Linear warm-up over `warmup` steps, then the cosine at `progress` (0..1) of the decay."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = min(1.0, max(0.0, progress))
    return peak * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def autocast(device: torch.device, bf16: bool):
    """bfloat16 autocast on a GPU when asked (the losses stay float32), else nothing."""
    if bf16 and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def validation_score(row: Dict[str, float]) -> float:
    """Sum over the heads of the validation loss relative to the shipped student's."""
    return sum(row[f"val_{name}"] / SHIPPED_VALIDATION[name] for name in LOSS_NAMES)


def save_atomic(obj, path: pathlib.Path) -> None:
    temporary = path.with_name(path.name + ".tmp")
    torch.save(obj, temporary)
    os.replace(temporary, path)


def write_log(rows: List[Dict[str, float]], run_dir: pathlib.Path) -> None:
    if not rows:
        return
    fields = sorted({key for row in rows for key in row}, key=lambda k: (k != "step", k))
    temporary = run_dir / "log.csv.tmp"
    with temporary.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(temporary, run_dir / "log.csv")
    plot_losses(rows, run_dir / "losses.png")


def plot_losses(rows: List[Dict[str, float]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    train = [r for r in rows if "train_global" in r]
    val = [r for r in rows if "val_global" in r]
    figure, axes = plt.subplots(1, 4, figsize=(18, 4))
    for axis, name in zip(axes, LOSS_NAMES):
        steps = np.array([r["step"] for r in train])
        values = np.array([r[f"train_{name}"] for r in train])
        axis.plot(steps, values, alpha=0.3, color="C0", label="train (per step)")
        if len(values) >= 25:
            kernel = np.ones(25) / 25
            axis.plot(steps[12:-12], np.convolve(values, kernel, mode="valid"), color="C0",
                      label="train (25-step mean)")
        if val:
            axis.plot([r["step"] for r in val], [r[f"val_{name}"] for r in val], "o-", color="C3",
                      label="validation")
        axis.set_title(f"{name} loss")
        axis.set_xlabel("step")
        axis.set_yscale("log")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    for index, name in enumerate(LOSS_NAMES):
        axes[3].plot([r["step"] for r in train], [r[f"w_{name}"] for r in train], label=f"w_{name}")
    axes[3].set_title("Kendall weights w = log sigma^2")
    axes[3].set_xlabel("step")
    axes[3].grid(alpha=0.3)
    axes[3].legend(fontsize=8)
    figure.tight_layout()
    temporary = path.with_name(path.stem + ".tmp.png")
    figure.savefig(temporary, dpi=90)
    plt.close(figure)
    os.replace(temporary, path)


def keep_freed_memory() -> None:
    """Tells glibc's malloc to keep what a step frees instead of returning it to the system.

    A step allocates and frees activations of up to 120 MB, which glibc serves with fresh
    mmaps; faulting their pages in again every step took half of each step's time (7.3 M minor
    faults and 29 s of system time in 8 steps). With mmap off and no trimming the heap settles at
    a step's peak. Not glibc: nothing to do.
    """
    import ctypes
    import ctypes.util

    m_trim_threshold, m_mmap_max = -1, -4
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt(m_mmap_max, 0)
    mallopt(m_trim_threshold, 2**31 - 1)


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=pathlib.Path, default=CACHE_ROOT / "targets-240x320")
    parser.add_argument("--run", type=pathlib.Path, default=CACHE_ROOT / "run")
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--minutes", type=float, default=0.0,
                        help="train for this much training time in all, resumes included, the "
                             "learning rate's cosine following the time instead of --steps (a "
                             "GPU session whose step rate is not known beforehand)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--validate-every", type=int, default=250)
    parser.add_argument("--max-minutes", type=float, default=0.0, help="stop (resumably) after this long")
    parser.add_argument("--no-imagenet", action="store_true", help="random encoder initialisation")
    parser.add_argument("--init", type=pathlib.Path, default=None,
                        help="start from these weights (a distill.bundle's init.pt) instead of the "
                             "ImageNet checkpoint's wheel")
    parser.add_argument("--student", choices=sorted(STUDENTS), default="shipped",
                        help="network configuration (distill/student.py)")
    parser.add_argument("--low-light-share", type=float, default=LOW_LIGHT_PROBABILITY,
                        help="share of images the low-light sensor darkens (0: none, as the shipped "
                             "student was trained)")
    parser.add_argument("--device", default="cpu", help="torch device: cpu, or cuda on a GPU")
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast on a GPU")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"--device {args.device}: this torch sees no GPU")
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    # The checkpoint's leading channels, sliced into the thinner student, feed denormal floats
    # through the first steps; flushing them to zero made a step 1.4x faster on x86.
    torch.set_flush_denormal(True)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    started = time.time()

    train = Targets(args.targets, "train", device)
    val = Targets(args.targets, "validation", device)
    print(f"{len(train)} training and {len(val)} validation images from {args.targets} on {device}",
          flush=True)

    args.run.mkdir(parents=True, exist_ok=True)
    checkpoint_path = args.run / "checkpoint.pt"
    config = STUDENTS[args.student]
    model = build_student(config, imagenet=not args.no_imagenet and args.init is None)
    if args.init is not None:
        try:
            model.load_state_dict(torch.load(args.init, map_location="cpu"))
        except (OSError, RuntimeError) as error:
            raise TrainError(f"--init {args.init} does not hold {args.student}'s weights: {error}") from error
    memory_format = torch.channels_last if device.type == "cuda" else torch.contiguous_format
    model = model.to(device, memory_format=memory_format)
    weights = torch.zeros(3, device=device, requires_grad=True)
    optimizer = torch.optim.Adam([*model.parameters(), weights], lr=args.lr)
    generator = torch.Generator(device=device).manual_seed(args.seed)
    rows: List[Dict[str, float]] = []
    step = 0
    trained_seconds = 0.0
    if checkpoint_path.is_file():
        state = torch.load(checkpoint_path, map_location="cpu")
        if state["config"] != dataclasses.asdict(config):
            raise TrainError(f"{checkpoint_path} was trained with another student configuration")
        model.load_state_dict(state["model"])
        with torch.no_grad():
            weights.copy_(state["weights"])
        optimizer.load_state_dict(state["optimizer"])
        rows = state["rows"]
        step = state["step"]
        trained_seconds = state.get("trained_seconds", 0.0)
        if state.get("generator_device", "cpu") == device.type:
            generator.set_state(state["generator"])
        else:  # another kind of machine: its generator's state does not transfer
            generator.manual_seed(args.seed + step)
            print(f"resumed on {device.type} after {state.get('generator_device', 'cpu')}: "
                  f"augmentation reseeded with {args.seed + step}", flush=True)
        print(f"resumed from {checkpoint_path} at step {step}", flush=True)
    model.train()

    def checkpoint() -> None:
        save_atomic({"model": model.state_dict(), "weights": weights.detach().clone(),
                     "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
                     "generator_device": device.type, "rows": rows, "step": step,
                     "trained_seconds": trained_seconds, "config": dataclasses.asdict(config),
                     "args": {k: str(v) for k, v in vars(args).items()}}, checkpoint_path)
        write_log(rows, args.run)

    def finished() -> bool:
        if args.minutes:
            return trained_seconds >= 60.0 * args.minutes
        return step >= args.steps

    while not finished():
        if args.max_minutes and time.time() - started > 60.0 * args.max_minutes:
            print(f"time limit reached at step {step}; rerun to resume", flush=True)
            checkpoint()
            return 0
        window = time.time()
        if args.minutes:
            rate = scheduled_rate(step, trained_seconds / (60.0 * args.minutes), args.lr, args.warmup)
        else:
            rate = learning_rate(step, args.steps, args.lr, args.warmup)
        for group in optimizer.param_groups:
            group["lr"] = rate
        indices = torch.randint(len(train), (args.batch_size,), generator=generator, device=device)
        batch = train.batch(indices)
        batch["image"] = photometric(batch["image"], generator, args.low_light_share)
        with autocast(device, args.bf16):
            outputs = model(batch["image"].contiguous(memory_format=memory_format))
        losses = task_losses([o.float() for o in outputs], batch)
        total = kendall_total(losses, weights)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        # One transfer from the device per step (each .item() would wait for the GPU on its own).
        values = torch.stack([total.detach(), *(losses[n].detach() for n in LOSS_NAMES),
                              *weights.detach()]).tolist()
        step += 1
        seconds = time.time() - window
        trained_seconds += seconds
        row = {"step": step, "lr": rate, "total": values[0], "seconds": seconds}
        for index, name in enumerate(LOSS_NAMES):
            row[f"train_{name}"] = values[1 + index]
            row[f"w_{name}"] = values[4 + index]
        last = finished()
        if step % args.validate_every == 0 or last:
            row.update({f"val_{k}": v for k, v in validate(model, val, args.batch_size, args.bf16).items()})
            score = validation_score(row)
            print(f"step {step}: validation " + ", ".join(
                f"{k} {row[f'val_{k}']:.4f}" for k in LOSS_NAMES) + f" (score {score:.3f})", flush=True)
            earlier = [validation_score(r) for r in rows if "val_global" in r]
            if not earlier or score < min(earlier):
                # Many epochs on a GPU can overfit (the global head did after 8 on the CPU): the
                # weights of the best validation step are kept beside the last ones.
                save_atomic({"model": model.state_dict(), "step": step, "config": dataclasses.asdict(config),
                             "validation": {k: row[f"val_{k}"] for k in LOSS_NAMES}, "score": score},
                            args.run / "best.pt")
        rows.append(row)
        if step % 20 == 0:
            recent = rows[-20:]
            goal = f"{trained_seconds / 60:.1f}/{args.minutes:g} min" if args.minutes else f"{step}/{args.steps}"
            print(f"step {step} ({goal}) {np.median([r['seconds'] for r in recent]):.3f} s/step "
                  + " ".join(f"{k} {np.mean([r[f'train_{k}'] for r in recent]):.4f}" for k in LOSS_NAMES)
                  + " w " + " ".join(f"{v:+.2f}" for v in values[4:]), flush=True)
        if step % args.checkpoint_every == 0 and not last:
            checkpoint()
    checkpoint()  # also when a resumed run had nothing left to do: the run folder is complete
    print(f"trained {step} steps ({trained_seconds / 60:.1f} min); checkpoint {checkpoint_path}", flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except TrainError as error:
        print(f"distill.train: error: {error}", file=sys.stderr)
        sys.exit(1)
