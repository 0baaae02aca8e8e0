"""Augmentation where the authors apply it (github xmz111/NowWAM, training/_core/datasets/lerobot/transforms/image.py).

Their ``VideoAugmentation`` runs on each camera's frames *after* the resize to the model's 224 x 224 input; the
rotation fill is one scalar, the mean over all channels of the (already cropped) frames; exposure and Gaussian noise
are not clamped on the way, the result is clamped once at the end. These tests measure what reaches the VAE.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import ImageAugment
from nowwam.data import augment_ops as ops
from nowwam.data.online_augment import AugmentAndEncode, augmented_frame_pixels
from nowwam.keys import IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY

NOISE_ONLY = dict(p=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0), exposure_ev=0.0,
                  crop_side=(1.0, 1.0), rotation_deg=0.0)


class _Capture(torch.nn.Module):
    """Stands in for the VAE: records its pixel input."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))
        self.seen = None

    def encode(self, pixels):
        self.seen = pixels.detach().clone()
        return pixels[..., ::8, ::8] * self.w


@pytest.mark.parametrize("source", [256, 512])
def test_gaussian_noise_reaching_the_vae_has_the_authors_std(source):
    n = 24
    grey = torch.full((n, 3, source, source), 128, dtype=torch.uint8)
    vae = _Capture()
    aug = ImageAugment(**NOISE_ONLY, generator=torch.Generator().manual_seed(0))
    AugmentAndEncode(vae, aug, size=224)(TensorDict({IMAGE_KEY: grey, WRIST_IMAGE_KEY: grey.clone()}, [n]))
    assert vae.seen.shape == (n, 3, 224, 448)
    unit = (vae.seen + 1) / 2  # back to [0, 1]
    # each camera draws its own choice and "colour only" carries no noise: the std of each camera that has noise
    per_row = torch.cat([(unit[..., :224] - 128 / 255).flatten(1).std(1), (unit[..., 224:] - 128 / 255).flatten(1).std(1)])
    with_noise = per_row[per_row > 1e-3]
    assert len(with_noise) > n // 2
    assert torch.allclose(with_noise, torch.full_like(with_noise, 0.015), rtol=0.05), with_noise


def test_cached_variants_are_augmented_at_the_vae_size_too():
    from types import SimpleNamespace

    grey = torch.full((2, 3, 512, 512), 128, dtype=torch.uint8)
    data = TensorDict({IMAGE_KEY: grey, WRIST_IMAGE_KEY: grey.clone()}, [2])
    ds = SimpleNamespace(data=data, path="mem")
    pixels = augmented_frame_pixels(ds, 224, ImageAugment(**NOISE_ONLY), 8, seed=0)(0, 16)
    unit = (pixels + 1) / 2 - 128 / 255
    per_row = torch.cat([unit[..., :224].flatten(1).std(1), unit[..., 224:].flatten(1).std(1)])
    with_noise = per_row[per_row > 1e-3]
    assert len(with_noise) > 4 and torch.allclose(with_noise, torch.full_like(with_noise, 0.015), rtol=0.05)


def test_rotation_fill_is_one_scalar_mean_over_all_channels():
    x = torch.zeros(1, 3, 9, 9)
    x[:, 0] = 0.9  # red image: per-channel means would be (0.9, 0, 0)
    out = ops.rotate_mean_fill(x, torch.tensor([45.0]))
    assert torch.allclose(out[0, :, 0, 0], torch.full((3,), 0.3), atol=1e-6)


def test_rotation_fill_is_taken_after_the_crop():
    # left half white, right half black; the crop keeps only the black right edge -> the fill is ~0, not 0.5
    x = torch.zeros(1, 3, 32, 32)
    x[..., :16] = 1.0
    aug = ImageAugment(p=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0),
                       exposure_ev=0.0, noise_std=0.0, crop_side=(0.4, 0.4), rotation_deg=45.0,
                       generator=torch.Generator().manual_seed(0))
    d = aug.draw(1)
    d.cx[:] = 1.0
    d.angle[:] = 45.0
    out = aug._apply(x.clone(), d)
    assert out[0, :, 0, 0].max() < 0.05


def test_exposure_and_noise_are_clamped_once_at_the_end():
    # 0.95 brightened by 2 ** 0.25 is 1.13: clamped before the noise, half the pixels would fall below 1;
    # clamped once at the end (the authors), a 0.015 noise leaves them all at 1
    x = torch.full((4, 3, 16, 16), 0.95)
    aug = ImageAugment(p=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0),
                       exposure_ev=0.25, crop_side=(1.0, 1.0), rotation_deg=0.0,
                       generator=torch.Generator().manual_seed(0))
    d = aug.draw(4)
    d.choice[:] = 2  # both colour and noise
    d.exposure[:] = 2 ** 0.25
    out = aug._apply(x.clone(), d)
    assert (out < 1 - 1e-6).float().mean() < 0.01
    assert out.max() <= 1 and out.min() >= 0
