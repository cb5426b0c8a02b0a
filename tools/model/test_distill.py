"""Tests for the distillation tools (tools/model/distill); stdlib unittest, a few seconds.

Run: .venv/bin/python -m unittest discover -s tools/model -p 'test_*.py'
"""

from __future__ import annotations

import unittest

import numpy as np
import torch

from distill import augment, disk_torch, student, targets, train


class CellDistribution(unittest.TestCase):
    def test_each_cell_is_a_distribution_over_64_pixels_and_a_dustbin(self):
        rng = np.random.default_rng(0)
        logits = rng.normal(0.0, 60.0, (16, 24))
        scores = 1.0 / (1.0 + np.exp(-logits / targets.DISK_TEMPERATURE))
        cells = targets.cell_distribution(scores)
        self.assertEqual(cells.shape, (65, 2, 3))
        np.testing.assert_allclose(cells.sum(axis=0), 1.0, atol=1e-6)
        self.assertTrue((cells >= 0).all())

    def test_confident_pixel_takes_its_cell_and_a_flat_cell_goes_to_the_dustbin(self):
        logits = np.full((8, 16), -300.0)
        logits[3, 5] = 120.0  # left cell: one confident pixel (y 3, x 5)
        scores = 1.0 / (1.0 + np.exp(-logits / targets.DISK_TEMPERATURE))
        cells = targets.cell_distribution(scores)
        self.assertGreater(cells[3 * 8 + 5, 0, 0], 0.99)
        self.assertGreater(cells[64, 0, 1], 0.99)

    def test_pooled_descriptors_are_unit_cell_means(self):
        rng = np.random.default_rng(1)
        dense = rng.normal(size=(4, 16, 8)).astype(np.float32)
        dense /= np.linalg.norm(dense, axis=0, keepdims=True)
        pooled = targets.pooled_descriptors(dense)
        self.assertEqual(pooled.shape, (4, 2, 1))
        expected = dense[:, 8:, :].mean(axis=(1, 2))
        np.testing.assert_allclose(pooled[:, 1, 0], expected / np.linalg.norm(expected), atol=1e-6)


class KendallWeighting(unittest.TestCase):
    def test_total_matches_the_papers_equation(self):
        losses = {"global": torch.tensor(0.5), "local": torch.tensor(0.25), "keypoints": torch.tensor(2.0)}
        weights = torch.tensor([0.1, -0.2, 0.3])
        expected = (np.exp(-0.1) * 0.5 + np.exp(0.2) * 0.25 + 2 * np.exp(-0.3) * 2.0 + 0.2)
        self.assertAlmostEqual(train.kendall_total(losses, weights).item(), expected, places=5)

    def test_optimal_weight_is_log_of_the_loss(self):
        # d/dw (exp(-w) L + w) = 0 at w = log L: the learned weight tracks the task's loss scale.
        w = torch.zeros(3, requires_grad=True)
        losses = {"global": torch.tensor(0.2), "local": torch.tensor(0.8), "keypoints": torch.tensor(1.5)}
        optimizer = torch.optim.SGD([w], lr=0.1)
        for _ in range(2000):
            optimizer.zero_grad()
            train.kendall_total(losses, w).backward()
            optimizer.step()
        np.testing.assert_allclose(w.detach().numpy(), np.log([0.2, 0.8, 3.0]), atol=1e-3)

    def test_task_losses_vanish_when_student_equals_teacher(self):
        batch = {"global": torch.nn.functional.normalize(torch.randn(2, 8), dim=1),
                 "local": torch.nn.functional.normalize(torch.randn(2, 4, 3, 5), dim=1),
                 "keypoints": torch.softmax(torch.randn(2, 65, 3, 5), dim=1)}
        logits = torch.log(batch["keypoints"])
        losses = train.task_losses((logits, batch["local"], batch["global"]), batch)
        self.assertAlmostEqual(losses["global"].item(), 0.0, places=6)
        self.assertAlmostEqual(losses["local"].item(), 0.0, places=6)
        entropy = -(batch["keypoints"] * logits).sum(dim=1).mean()
        self.assertAlmostEqual(losses["keypoints"].item(), entropy.item(), places=5)


class Augmentation(unittest.TestCase):
    def test_photometric_keeps_shape_and_range_and_changes_pixels(self):
        generator = torch.Generator().manual_seed(0)
        images = torch.rand(8, 1, 32, 40)
        augmented = augment.photometric(images.clone(), generator)
        self.assertEqual(augmented.shape, images.shape)
        self.assertTrue(((augmented >= 0) & (augmented <= 1)).all())
        self.assertGreater((augmented - images).abs().mean().item(), 1e-3)

    def test_low_light_frames_are_brightened_to_the_runtimes_exposure_target(self):
        generator = torch.Generator().manual_seed(0)
        images = torch.rand(64, 1, 48, 64) * 0.8 + 0.1
        dark = augment.low_light(images.clone(), generator)
        changed = (dark - images).abs().flatten(1).mean(dim=1) > 1e-3
        self.assertTrue(8 <= changed.sum().item() <= 28)  # a quarter of 64, give or take
        levels = torch.quantile(dark[changed].flatten(1), augment.EXPOSURE_PERCENTILE, dim=1)
        # Gain-limited frames (the darkest exposures) stay below the target, none goes above it.
        self.assertTrue((levels <= augment.EXPOSURE_TARGET + 2.0 / 255.0).all())
        self.assertGreater((levels > augment.EXPOSURE_TARGET - 2.0 / 255.0).float().mean().item(), 0.3)
        self.assertTrue(torch.equal(dark[~changed], images[~changed]))

    def test_low_light_noise_grows_as_the_exposure_shortens(self):
        flat = torch.full((2, 1, 64, 64), 0.5)
        generator = torch.Generator().manual_seed(0)
        saved = augment.LOW_LIGHT_EXPOSURE
        try:
            spread = {}
            for exposure in (0.3, 0.03):
                augment.LOW_LIGHT_EXPOSURE = (exposure, exposure)
                frame = augment.low_light(flat.clone(), generator, share=1.0)
                spread[exposure] = (frame.std() / frame.mean()).item()
        finally:
            augment.LOW_LIGHT_EXPOSURE = saved
        self.assertGreater(spread[0.03], 2.0 * spread[0.3])

    def test_motion_blur_kernels_preserve_a_flat_image(self):
        generator = torch.Generator().manual_seed(0)
        flat = torch.full((6, 1, 20, 20), 0.4)
        blurred = augment.motion_blur(flat, generator)
        torch.testing.assert_close(blurred, flat)


class ImagenetInitialisation(unittest.TestCase):
    def test_copied_layers_compute_what_the_rgb_checkpoint_computes_on_gray(self):
        import torchvision

        torch.manual_seed(0)
        reference = torchvision.models.mobilenet_v2(weights=None)
        with torch.no_grad():
            for module in reference.modules():
                if isinstance(module, torch.nn.BatchNorm2d):
                    module.running_mean.uniform_(-0.5, 0.5)
                    module.running_var.uniform_(1e-4, 2.0)
                    module.weight.uniform_(0.5, 1.5)
                    module.bias.uniform_(-0.2, 0.2)
        reference.eval()
        model = student.HfNet(student.SHIPPED).eval()
        counts = student.init_from_imagenet(model, reference.state_dict())
        self.assertGreater(counts["exact"], 250)
        self.assertGreater(counts["partial"], 0)
        gray = torch.rand(1, 1, 64, 96)
        mean = torch.tensor(student.IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(student.IMAGENET_STD).view(1, 3, 1, 1)
        with torch.no_grad():
            expected = reference.features[:5]((gray.repeat(1, 3, 1, 1) - mean) / std)
            x = (gray - 0.5) * 2.0
            for layer in model.encoder.layers[:5]:
                x = layer(x)
        # Zero padding differs at the border (the gray stem pads 0.5 gray, not the mean).
        interior = (Ellipsis, slice(2, -2), slice(2, -2))
        torch.testing.assert_close(x[interior], expected[interior], atol=1e-4, rtol=1e-4)

    def test_the_thinner_shipped_student_starts_from_the_checkpoints_leading_channels(self):
        import torchvision

        torch.manual_seed(0)
        reference = torchvision.models.mobilenet_v2(weights=None).state_dict()
        model = student.HfNet(student.W075_SEPARABLE)
        counts = student.init_from_imagenet(model, reference)
        beyond_layer_17 = [k for k in reference if k.startswith(("features.18.", "classifier."))]
        self.assertEqual(counts["skipped"], len(beyond_layer_17))
        self.assertGreater(counts["partial"], 200)
        own = model.state_dict()
        expand = own["encoder.layers.3.block.0.0.weight"]
        torch.testing.assert_close(expand, reference["features.3.conv.0.0.weight"][: expand.shape[0], : expand.shape[1]])


class DiskInPlainTorch(unittest.TestCase):
    """distill/disk_torch.py, the GPU session's local teacher, against kornia's DISK."""

    def kornia_disk(self):
        from kornia.feature.disk import DISK

        torch.manual_seed(0)
        model = DISK(desc_dim=disk_torch.DESCRIPTOR_DIM).eval()
        with torch.no_grad():  # PReLU slopes away from their 0.25 start, so the gates matter
            for name, tensor in model.named_parameters():
                if name.endswith(".1.weight") and tensor.ndim == 1:
                    tensor.uniform_(-0.5, 0.5)
        return model

    def test_the_released_checkpoints_tensors_load_one_to_one_and_compute_what_kornia_computes(self):
        from teachers.disk_teacher import DiskContract

        reference = self.kornia_disk()
        state = {f"unet.{k}": v for k, v in reference.unet.state_dict().items()}
        image = torch.rand(2, 1, 48, 64)
        with torch.no_grad():
            want = DiskContract(reference.unet).eval()(image)
            got = disk_torch.teacher(state)(image)
        for w, g in zip(want, got):
            torch.testing.assert_close(g, w, atol=1e-5, rtol=1e-4)

    def test_a_checkpoint_with_a_tensor_it_does_not_use_is_refused(self):
        state = {f"unet.{k}": v for k, v in self.kornia_disk().unet.state_dict().items()}
        state["unet.path_up.4.conv.3.weight"] = torch.zeros(1)
        with self.assertRaises(KeyError):
            disk_torch.load(state)


class TargetsOnABatch(unittest.TestCase):
    def test_batched_targets_are_the_per_image_targets(self):
        rng = np.random.default_rng(2)
        scores = (1.0 / (1.0 + np.exp(-rng.normal(0.0, 60.0, (3, 16, 24)) / 16.0))).astype(np.float32)
        batch = targets.cell_distributions(torch.from_numpy(scores)).numpy()
        for index in range(3):
            np.testing.assert_array_equal(batch[index], targets.cell_distribution(scores[index]))


class TimeSchedule(unittest.TestCase):
    def test_the_time_schedule_warms_up_by_steps_then_follows_the_cosine_of_the_time(self):
        self.assertAlmostEqual(train.scheduled_rate(0, 0.9, 1e-3, 100), 1e-5)
        self.assertAlmostEqual(train.scheduled_rate(150, 0.0, 1e-3, 100), 1e-3)
        self.assertAlmostEqual(train.scheduled_rate(150, 0.5, 1e-3, 100), 1e-3 * (0.01 + 0.99 * 0.5))
        self.assertAlmostEqual(train.scheduled_rate(150, 2.0, 1e-3, 100), 1e-5)
        # The step schedule is the time schedule at the share of the steps after the warm-up.
        self.assertAlmostEqual(train.learning_rate(1100, 2100, 1e-3, 100),
                               train.scheduled_rate(1100, 0.5, 1e-3, 100))


if __name__ == "__main__":
    unittest.main()
