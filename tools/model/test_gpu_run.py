"""The GPU session's one command (distill/gpu_run.sh), rehearsed on the CPU with a tiny bundle.

A device session is lent rarely and for 15 minutes; this test keeps its script working between
them: a bundle in distill.bundle's format (random DISK weights, random global descriptors, a few
noise crops), the script with DEVICE=cpu for a few seconds of training, then the parts it leaves
in $OUT rejoined and resumed by the same script, as a later session would, and distill/gpu_collect.sh
exporting the result into the caller's relative folders. About 30 s.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import torch
from PIL import Image

from distill import bundle, disk_torch, student, train

HERE = pathlib.Path(__file__).resolve().parent
SCRIPT = HERE / "distill" / "gpu_run.sh"
COLLECT = HERE / "distill" / "gpu_collect.sh"
HEIGHT, WIDTH = 64, 96


def make_bundle(root: pathlib.Path, count: int = 10) -> None:
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    entries = []
    for number in range(count):
        name = f"{number:016x}.webp"
        pixels = rng.integers(0, 256, (HEIGHT // 8, WIDTH // 8), dtype=np.uint8)
        Image.fromarray(pixels).resize((WIDTH, HEIGHT), Image.BILINEAR).save(root / "images" / name, "WEBP")
        entries.append({"file": name, "image": f"pool/{number}.jpg",
                        "split": "validation" if number < 2 else "train"})
    torch.manual_seed(0)
    disk = disk_torch.DiskUnet()
    torch.save({"extractor": {disk_torch.checkpoint_key(k): v for k, v in disk.state_dict().items()}},
               root / "disk.pt")
    torch.save(student.build_student(student.W075, imagenet=False).state_dict(), root / "init.pt")
    descriptors = rng.normal(size=(count, student.W075.global_dim))
    np.save(root / "global.npy", (descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)).astype(np.float16))
    (root / "index.json").write_text(json.dumps({
        "format": bundle.FORMAT, "height": HEIGHT, "width": WIDTH, "student": "w075",
        "webp_quality": 80, "images": entries, "sources": {}}))


def run_script(bundle_dir: pathlib.Path, out: pathlib.Path, work: pathlib.Path, **extra: str) -> str:
    env = dict(os.environ, OUT=str(out), BUNDLE=str(bundle_dir), WORK=str(work), DEVICE="cpu",
               MINUTES="0.02", BATCH="4", PYTHON=sys.executable)
    env.update(extra)
    result = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True, timeout=600)
    if result.returncode != 0:
        raise AssertionError(f"gpu_run.sh failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return result.stdout


class GpuRunRehearsal(unittest.TestCase):
    def test_the_session_script_trains_from_a_bundle_and_a_second_session_resumes_its_parts(self):
        with tempfile.TemporaryDirectory() as scratch:
            scratch = pathlib.Path(scratch)
            make_bundle(scratch / "bundle")
            log = run_script(scratch / "bundle", scratch / "out1", scratch / "work1")
            self.assertIn("10 targets in", log)
            parts = sorted((scratch / "out1").glob("checkpoint.pt.part-*"))
            self.assertTrue(parts)
            self.assertTrue(all(p.stat().st_size <= 16 * 2**20 for p in parts))
            for name in ("gpu_run.log", "training-log.csv", "losses.png", "best.pt"):
                self.assertTrue((scratch / "out1" / name).is_file(), name)
            joined = scratch / "joined.pt"
            joined.write_bytes(b"".join(p.read_bytes() for p in parts))
            first = torch.load(joined, map_location="cpu")
            self.assertEqual(first["config"]["width"], 0.75)
            self.assertGreater(first["step"], 0)

            log = run_script(scratch / "bundle", scratch / "out2", scratch / "work2",
                             RESUME=str(scratch / "out1"),
                             MINUTES=str(first["trained_seconds"] / 60.0 + 0.02))
            self.assertIn("resumed from", log)
            parts = sorted((scratch / "out2").glob("checkpoint.pt.part-*"))
            joined.write_bytes(b"".join(p.read_bytes() for p in parts))
            second = torch.load(joined, map_location="cpu")
            self.assertGreater(second["step"], first["step"])
            self.assertGreaterEqual(second["trained_seconds"], first["trained_seconds"] + 0.02 * 60)
            best = torch.load(scratch / "out2" / "best.pt", map_location="cpu")
            self.assertLessEqual(best["step"], second["step"])
            self.assertEqual(best["score"], min(train.validation_score(r) for r in second["rows"] if "val_global" in r))

            # Back "here": relative folders are taken from the caller's directory, as typed.
            result = subprocess.run(["bash", str(COLLECT), "out2", "run", "models/student"], cwd=scratch,
                                    env=dict(os.environ, HFLOC_VENV=str(pathlib.Path(sys.executable).parent.parent)),
                                    capture_output=True, text=True, timeout=600)
            self.assertEqual(result.returncode, 0, f"{result.stdout}\n{result.stderr}")
            for folder in ("models/student", "models/student-best"):
                for name in ("hfnet-fp32.onnx", "hfnet-int8.onnx", "hfnet.json"):
                    self.assertTrue((scratch / folder / name).is_file(), f"{folder}/{name}")
            self.assertTrue((scratch / "run" / "checkpoint.pt").is_file())

    def test_a_bundle_whose_image_is_missing_is_refused_by_name(self):
        with tempfile.TemporaryDirectory() as scratch:
            root = pathlib.Path(scratch) / "bundle"
            make_bundle(root, count=3)
            (root / "images" / f"{1:016x}.webp").unlink()
            with self.assertRaisesRegex(bundle.BundleError, f"{1:016x}.webp"):
                bundle.Bundle.open(root)


if __name__ == "__main__":
    unittest.main()
