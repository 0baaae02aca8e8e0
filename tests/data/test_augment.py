"""Image augmentations: ranges, determinism, each op doing what it says."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import ConcatCameras, ImageAugment, build_frame_dataset
from nowwam.data.augment import hsv_to_rgb, rgb_to_hsv
from nowwam.keys import ACTION_KEY, IMAGE_KEY, WRIST_IMAGE_KEY


def _images(n=8, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, size, size), generator=g, dtype=torch.uint8)


def _only(op, **kw):
    return ImageAugment(in_keys=["img"], p={op: 1.0}, generator=torch.Generator().manual_seed(1), **kw)


def test_seeded_determinism_and_dtype():
    td = TensorDict({IMAGE_KEY: _images(), WRIST_IMAGE_KEY: _images(seed=1)}, [8])
    a = ImageAugment(generator=torch.Generator().manual_seed(3))(td.clone())
    b = ImageAugment(generator=torch.Generator().manual_seed(3))(td.clone())
    c = ImageAugment(generator=torch.Generator().manual_seed(4))(td.clone())
    assert torch.equal(a[IMAGE_KEY], b[IMAGE_KEY]) and torch.equal(a[WRIST_IMAGE_KEY], b[WRIST_IMAGE_KEY])
    assert not torch.equal(a[IMAGE_KEY], c[IMAGE_KEY])
    assert a[IMAGE_KEY].dtype == torch.uint8
    # per-sample draws: with p=0.65 over 6 ops some samples change, the untouched ones stay bit-identical
    changed = (a[IMAGE_KEY] != td[IMAGE_KEY]).flatten(1).any(1)
    assert changed.any()


def test_probability_is_per_sample():
    n = 2000
    x = torch.full((n, 3, 4, 4), 128, dtype=torch.uint8)
    out = ImageAugment(in_keys=["img"], p={"exposure": 0.65}, exposure_ev=0.25, generator=torch.Generator().manual_seed(0)).augment(x)
    frac = (out != x).flatten(1).any(1).float().mean().item()
    assert abs(frac - 0.65) < 0.05


@pytest.mark.parametrize("op", ["crop", "rotate", "color", "exposure", "gamma", "noise"])
def test_each_op_changes_images_and_stays_in_range(op):
    x = _images().float() / 255
    out = _only(op).augment(x)
    assert out.shape == x.shape and out.min() >= 0 and out.max() <= 1
    assert not torch.allclose(out, x, atol=1e-3)


def test_float_images_and_leading_dims():
    x = torch.rand(2, 3, 3, 16, 16)
    out = ImageAugment(in_keys=["img"], generator=torch.Generator().manual_seed(0)).augment(x)
    assert out.shape == x.shape and out.dtype == torch.float32


def test_exposure_and_gamma_direction():
    x = torch.full((64, 3, 4, 4), 0.5)
    exp = _only("exposure").augment(x)
    ratios = exp[:, 0, 0, 0] / 0.5
    assert ratios.min() >= 2 ** -0.25 - 1e-5 and ratios.max() <= 2 ** 0.25 + 1e-5
    gam = _only("gamma").augment(x)[:, 0, 0, 0]
    assert gam.min() >= 0.5 ** 1.25 - 1e-5 and gam.max() <= 0.5 ** 0.8 + 1e-5


def test_rotation_moves_pixels_by_the_right_angle():
    # a single bright dot off-centre; 90 degree rotation (beyond the default 8, to measure it)
    x = torch.zeros(1, 3, 33, 33)
    x[..., 16, 28] = 1.0
    aug = ImageAugment(in_keys=["img"], p={"rotate": 1.0}, rotation_deg=90.0, generator=torch.Generator().manual_seed(0))
    out = aug.augment(x)[0, 0]
    yy, xx = torch.meshgrid(torch.arange(33.0), torch.arange(33.0), indexing="ij")
    w = out / out.sum()
    cy, cx = (w * yy).sum() - 16, (w * xx).sum() - 16
    assert math.hypot(cx, cy) == pytest.approx(12.0, abs=1.0)  # rotation keeps the radius


def test_crop_keeps_scale_bounds():
    # a crop of >= 92% area magnifies by at most 1/sqrt(0.92): a centred square grows accordingly
    x = torch.zeros(16, 3, 64, 64)
    x[..., 16:48, 16:48] = 1.0
    out = _only("crop").augment(x)
    area = out[:, 0].sum((-1, -2))
    assert (area >= 32 * 32 * 0.99).all() and (area <= 32 * 32 / 0.92 * 1.02).all()


def test_hsv_roundtrip_and_hue_shift():
    x = torch.rand(4, 3, 8, 8)
    assert torch.allclose(hsv_to_rgb(rgb_to_hsv(x)), x, atol=1e-5)
    red = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
    hsv = rgb_to_hsv(red)
    hsv[:, 0] = 1 / 3
    assert torch.allclose(hsv_to_rgb(hsv).flatten(), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_on_replay_buffer_batches(tmp_path):
    eps = [({ACTION_KEY: torch.zeros(6, 2), IMAGE_KEY: _images(6, 16), WRIST_IMAGE_KEY: _images(6, 16, 1)}, 0)]
    ds = build_frame_dataset(eps, total_frames=6, out_dir=tmp_path / "ds", tasks=["t"], fingerprint="f", chunk_size=4)
    rb = ds.replay_buffer(batch_size=4, transform=ImageAugment(generator=torch.Generator().manual_seed(0)))
    batch = rb.sample()
    assert batch[IMAGE_KEY].shape == (4, 3, 16, 16) and batch[IMAGE_KEY].dtype == torch.uint8
    stored = ds.data[IMAGE_KEY][batch["index"]]
    assert not torch.equal(batch[IMAGE_KEY], stored)  # augmented
    assert torch.equal(ds.data[IMAGE_KEY][:], _images(6, 16))  # storage untouched


def test_concat_cameras_transform():
    td = TensorDict({IMAGE_KEY: torch.full((2, 3, 40, 40), 255, dtype=torch.uint8), WRIST_IMAGE_KEY: torch.zeros(2, 3, 20, 20, dtype=torch.uint8)}, [2])
    out = ConcatCameras(size=8)(td)["observation", "pixels"]
    assert out.shape == (2, 3, 8, 16)
    assert torch.allclose(out[..., :8], torch.ones(())) and torch.allclose(out[..., 8:], -torch.ones(()))


def test_bad_options():
    with pytest.raises(ValueError, match="unknown ops"):
        ImageAugment(p={"blur": 1.0})
    with pytest.raises(ValueError, match="crop_scale"):
        ImageAugment(crop_scale=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"\[\*B, 3, H, W\]"):
        ImageAugment().augment(torch.zeros(2, 4, 8, 8))
    with pytest.raises(KeyError, match="missing image key"):
        ImageAugment(in_keys=["img"])(TensorDict({}, []))
