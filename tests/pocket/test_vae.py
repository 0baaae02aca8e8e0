"""Pocket VAE: training lowers the reconstruction error; latent statistics come from the data."""
import math

import pytest
import torch
import torch.nn.functional as F

from nowwam.modules.encoders import Flux2LatentEncoder
from nowwam.pocket.vae import VAEConfig, make_vae, reconstruction_psnr, save_reconstructions, set_latent_stats, train_vae

SMALL = dict(block_out_channels=(8, 16, 16, 16), norm_num_groups=4, crop=16, batch_size=8)


def smooth_images(n: int, seed: int = 0) -> torch.Tensor:
    """Low-frequency colour fields ``uint8 [n, 3, 32, 64]`` (learnable in a few steps)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(n, 3, 2, 4, generator=g)
    return (F.interpolate(coarse, size=(32, 64), mode="bilinear", align_corners=False) * 255).round().byte()


def test_training_lowers_reconstruction_error():
    images = smooth_images(16)
    cfg = VAEConfig(**SMALL, lr=3e-3, minutes=0, max_steps=40)
    vae = make_vae(cfg, sample_size=32)
    report = train_vae(vae, images[:12], images[12:], cfg, eval_every=20, progress=False)
    mse = [h["mse"] for h in report["history"]]
    assert report["steps"] == 40 and len(mse) == 40
    assert sum(mse[-5:]) < 0.8 * sum(mse[:5])
    assert report["psnr_held_out"] > report["psnr_initial"] + 1.0
    assert "psnr_held_out" in report["history"][19]


def test_latent_normalisation_statistics_are_set_from_the_data():
    images = smooth_images(8)
    vae = make_vae(VAEConfig(**SMALL), sample_size=32)
    # a fresh VAE's statistics are the BatchNorm defaults, not the data's
    assert torch.equal(vae.bn.running_mean, torch.zeros(128)) and torch.equal(vae.bn.running_var, torch.ones(128))
    enc = Flux2LatentEncoder(vae)
    pixels = images.float() / 127.5 - 1
    before = enc.encode(pixels)
    assert before.mean((0, 2, 3)).abs().max() > 0.01  # the defaults leave the latents un-normalised
    mean, var = set_latent_stats(vae, images, batch_size=3)  # several batches
    z = enc.encode(pixels)
    assert z.mean((0, 2, 3)).abs().max() < 1e-4
    assert torch.allclose(z.var((0, 2, 3), unbiased=False), torch.ones(128), atol=1e-2)
    assert not torch.equal(mean, torch.zeros(128))


def test_psnr_and_reconstruction_png(tmp_path):
    images = smooth_images(3)
    vae = make_vae(VAEConfig(**SMALL), sample_size=32)
    psnr = reconstruction_psnr(vae, images)
    assert math.isfinite(psnr) and 0 < psnr < 40
    save_reconstructions(vae, images, tmp_path / "rec.png", n=2)
    from PIL import Image

    assert Image.open(tmp_path / "rec.png").size == (2 * 128, 2 * 64)  # 2x upscaled [frame | reconstruction] x 2


@pytest.mark.parametrize("bad", [dict(crop=20), dict(minutes=0, max_steps=None), dict(max_steps=0),
                                 dict(norm_num_groups=7)])
def test_bad_config_is_refused(bad):
    with pytest.raises(ValueError):
        VAEConfig(**bad)
