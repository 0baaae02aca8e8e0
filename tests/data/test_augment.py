"""Image augmentation: the authors' gating and parameter statistics, each primitive doing what it says."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import ConcatCameras, ImageAugment, build_frame_dataset
from nowwam.data import augment_ops as ops
from nowwam.data.augment_ops import hsv_to_rgb, rgb_to_hsv
from nowwam.keys import ACTION_KEY, IMAGE_KEY, WRIST_IMAGE_KEY


def _images(n=8, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, size, size), generator=g, dtype=torch.uint8)


def _aug(seed=0, **kw):
    return ImageAugment(in_keys=["img"], generator=torch.Generator().manual_seed(seed), **kw)


def test_seeded_determinism_and_dtype():
    td = TensorDict({IMAGE_KEY: _images(), WRIST_IMAGE_KEY: _images(seed=1)}, [8])
    a = ImageAugment(generator=torch.Generator().manual_seed(3))(td.clone())
    b = ImageAugment(generator=torch.Generator().manual_seed(3))(td.clone())
    c = ImageAugment(generator=torch.Generator().manual_seed(4))(td.clone())
    assert torch.equal(a[IMAGE_KEY], b[IMAGE_KEY]) and torch.equal(a[WRIST_IMAGE_KEY], b[WRIST_IMAGE_KEY])
    assert not torch.equal(a[IMAGE_KEY], c[IMAGE_KEY])
    assert a[IMAGE_KEY].dtype == torch.uint8


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_fraction_untouched_is_one_minus_p_and_the_coin_is_shared_by_cameras(dtype):
    n = 1500
    img = _images(n, 8)
    img = img if dtype == torch.uint8 else img.float() / 255
    td = TensorDict({IMAGE_KEY: img, WRIST_IMAGE_KEY: img.clone()}, [n])
    out = ImageAugment(generator=torch.Generator().manual_seed(0))(td.clone())
    same = [(out[k] == td[k]).flatten(1).all(1) for k in (IMAGE_KEY, WRIST_IMAGE_KEY)]
    assert abs(same[0].float().mean().item() - 0.35) < 0.04  # 3 sigma ~ 0.037
    assert torch.equal(same[0], same[1])  # one coin per sample, not per camera
    assert out[IMAGE_KEY].dtype == dtype and out[IMAGE_KEY].min() >= 0


def test_choice_statistics_and_parameter_ranges():
    d = _aug().draw(20000)
    assert abs(d.augment.float().mean().item() - 0.65) < 0.015
    aug = d.augment
    # each camera draws one of {corruption, colour, both, both}: colour 3/4, noise 3/4, both 1/2
    assert abs(d.colour[aug].float().mean().item() - 0.75) < 0.02
    assert abs(d.noise[aug].float().mean().item() - 0.75) < 0.02
    assert abs((d.colour & d.noise)[aug].float().mean().item() - 0.5) < 0.02
    assert d.side.min() >= 0.92 and d.side.max() <= 1.0 and d.side.std() > 0.02  # side fraction, not area
    assert (d.side ** 2).min() >= 0.84  # area 0.85-1
    assert d.angle.abs().max() <= 8.0 and d.angle.abs().max() > 7.5
    assert d.gamma.min() >= 0.8 and d.gamma.max() <= 1.25
    assert d.exposure.min() >= 2 ** -0.25 and d.exposure.max() <= 2 ** 0.25
    assert (d.brightness - 1).abs().max() <= 0.3 and (d.saturation - 1).abs().max() <= 0.25 and d.hue.abs().max() <= 0.04
    # the jitter order is a per-sample permutation, and all 24 orders occur
    assert torch.equal(d.order.sort(1).values, torch.arange(4).expand(20000, 4))
    assert len({tuple(r) for r in d.order.tolist()}) == 24


def test_every_augmented_sample_is_cropped_and_rotated():
    # a constant image: colour and noise change values, but only the warp changes a gradient image's geometry;
    # with p=1, colour-free and noise-free draws are impossible to tell apart from the identity unless cropped
    x = torch.linspace(0, 1, 32).expand(64, 3, 32, 32).contiguous()
    aug = _aug(noise_std=0.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0),
               exposure_ev=0.0, p=1.0)
    out = aug.augment(x)
    assert (out - x).abs().flatten(1).amax(1).min() > 1e-3


def test_crop_side_fraction():
    # a centred square of side 32 in 64 px grows by exactly 1 / side after a centred crop
    x = torch.zeros(3, 3, 64, 64)
    x[..., 16:48, 16:48] = 1.0
    side = torch.tensor([1.0, 0.96, 0.92])
    out = ops.crop_resize(x, side, torch.zeros(3), torch.zeros(3))
    area = out[:, 0].sum((-1, -2))
    assert torch.allclose(area, 32 * 32 / side ** 2, rtol=0.02)


def test_rotation_fill_is_the_image_mean_and_angle_is_right():
    x = torch.rand(2, 3, 33, 33)
    out = ops.rotate_mean_fill(x, torch.tensor([8.0, -8.0]))
    mean = x.mean((-3, -2, -1))  # one scalar over all channels, as the authors' fill
    for i in range(2):
        assert torch.allclose(out[i, :, 0, 0], mean[i].expand(3), atol=1e-6)  # corners are uncovered by an 8 degree turn
    dot = torch.zeros(1, 3, 33, 33)
    dot[..., 16, 28] = 1.0
    rot = ops.rotate_mean_fill(dot, torch.tensor([90.0]))[0, 0] - dot.mean()
    yy, xx = torch.meshgrid(torch.arange(33.0), torch.arange(33.0), indexing="ij")
    w = rot.clamp_min(0) / rot.clamp_min(0).sum()
    assert math.hypot((w * xx).sum() - 16, (w * yy).sum() - 16) == pytest.approx(12.0, abs=1.0)


def test_photometric_primitives():
    x = torch.full((4, 3, 4, 4), 0.5)
    assert torch.allclose(ops.adjust_brightness(x, torch.tensor([1.2] * 4)), torch.full_like(x, 0.6))
    assert torch.allclose(ops.adjust_contrast(x, torch.tensor([0.7] * 4)), x)  # a flat image has no contrast
    red = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
    assert torch.allclose(ops.adjust_hue(red, torch.tensor([1 / 3])).flatten(), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    y = torch.rand(4, 3, 8, 8)
    assert torch.allclose(hsv_to_rgb(rgb_to_hsv(y)), y, atol=1e-5)


def test_order_photometric_then_noise_then_warp():
    # gamma before noise: with noise only on a black image the output is the clamped noise, then warped;
    # doing colour after noise would change the noise's spread
    x = torch.zeros(256, 3, 16, 16)
    out = _aug(p=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0), exposure_ev=0.0,
               rotation_deg=0.0, crop_side=(1.0, 1.0)).augment(x)
    noisy = (out != 0).flatten(1).any(1)
    assert abs(noisy.float().mean().item() - 0.75) < 0.08  # corruption or both
    assert out[noisy].max() < 0.1


def test_float_images_and_leading_dims():
    x = torch.rand(2, 3, 3, 16, 16)
    out = _aug().augment(x)
    assert out.shape == x.shape and out.dtype == torch.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_runs_on_cuda():
    x = _images(16, 16).cuda()
    out = _aug().augment(x)
    assert out.device.type == "cuda" and out.dtype == torch.uint8


def test_on_replay_buffer_batches(tmp_path):
    eps = [({ACTION_KEY: torch.zeros(6, 2), IMAGE_KEY: _images(6, 16), WRIST_IMAGE_KEY: _images(6, 16, 1)}, 0)]
    ds = build_frame_dataset(eps, total_frames=6, out_dir=tmp_path / "ds", tasks=["t"], fingerprint="f", chunk_size=4)
    rb = ds.replay_buffer(batch_size=6, transform=ImageAugment(p=1.0, generator=torch.Generator().manual_seed(0)))
    batch = rb.sample()
    assert batch[IMAGE_KEY].shape == (6, 3, 16, 16) and batch[IMAGE_KEY].dtype == torch.uint8
    stored = ds.data[IMAGE_KEY][batch["index"]]
    assert not torch.equal(batch[IMAGE_KEY], stored)  # augmented
    assert torch.equal(ds.data[IMAGE_KEY][:], _images(6, 16))  # storage untouched


def test_concat_cameras_transform():
    td = TensorDict({IMAGE_KEY: torch.full((2, 3, 40, 40), 255, dtype=torch.uint8), WRIST_IMAGE_KEY: torch.zeros(2, 3, 20, 20, dtype=torch.uint8)}, [2])
    out = ConcatCameras(size=8)(td)["observation", "pixels"]
    assert out.shape == (2, 3, 8, 16)
    assert torch.allclose(out[..., :8], torch.ones(())) and torch.allclose(out[..., 8:], -torch.ones(()))


def test_bad_options():
    with pytest.raises(ValueError, match="per-sample probability"):
        ImageAugment(p={"blur": 1.0})
    with pytest.raises(ValueError, match="crop_side"):
        ImageAugment(crop_side=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"\[\*B, 3, H, W\]"):
        ImageAugment().augment(torch.zeros(2, 4, 8, 8))
    with pytest.raises(KeyError, match="missing image key"):
        ImageAugment(in_keys=["img"])(TensorDict({}, [1]))
