"""The authors' RoboCasa augmentation (github xmz111/NowWAM, training/robocasa_data.py ``augment_image``).

Every sample, no coin: a 95 % window (each side) of the stored ego view at a random integer offset, squashed to
224 x 224, then brightness U(0.7, 1.3), contrast U(0.6, 1.4), saturation U(0.5, 1.5), hue U(-0.08, 0.08) in a random
order; no gamma, exposure, noise or rotation.
"""
from __future__ import annotations

import torch

from nowwam.data.augment_robocasa import RoboCasaAugment
from nowwam.training.config import PRESETS


def test_always_a_95_percent_window_squashed_to_224():
    ramp = torch.arange(256.0).expand(8, 3, 168, 256) / 255  # value = column / 255
    aug = RoboCasaAugment(size=224, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0,
                          generator=torch.Generator().manual_seed(0))
    out = aug.augment(ramp)
    assert out.shape == (8, 3, 224, 224)
    cols = out[:, 0, 100] * 255
    span = cols[:, -1] - cols[:, 0]
    assert torch.all((span > 238) & (span < 243)), span  # int(256 * 0.95) = 243 columns survive
    left = cols[:, 0]
    assert torch.all((left >= 0) & (left <= 256 - 243 + 1)) and left.std() > 0.5  # random offsets


def test_no_coin_no_noise_no_rotation():
    grey = torch.full((16, 3, 168, 256), 100, dtype=torch.uint8)
    out = RoboCasaAugment(generator=torch.Generator().manual_seed(1)).augment(grey)
    assert out.dtype == torch.float32 and out.shape == (16, 3, 224, 224)
    flat = out.flatten(1)
    assert torch.all(flat.std(1) < 1e-4)  # a flat image stays flat: no noise, no rotation fill, no crop edge
    assert torch.all((flat.mean(1) - 100 / 255).abs() > 1e-4)  # and every sample is changed (brightness)


def test_jitter_ranges():
    d = RoboCasaAugment(generator=torch.Generator().manual_seed(0)).draw(4000, 168, 256)
    for name, lo, hi in (("brightness", 0.7, 1.3), ("contrast", 0.6, 1.4), ("saturation", 0.5, 1.5), ("hue", -0.08, 0.08)):
        v = getattr(d, name)
        assert v.min() >= lo and v.max() <= hi and v.min() < lo + 0.01 and v.max() > hi - 0.01, name
    assert (d.order.sort(1).values == torch.arange(4)).all() and len({tuple(r) for r in d.order.tolist()}) == 24


def test_the_preset_picks_it():
    assert PRESETS["robocasa_authors"]().data.augment_recipe == "robocasa"
    assert PRESETS["libero_authors"]().data.augment_recipe == "libero"
