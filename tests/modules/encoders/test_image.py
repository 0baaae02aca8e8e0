"""Tests of nowwam.modules.encoders.image (tiny random VAEs, CPU)."""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F
from diffusers import AutoencoderKL, AutoencoderKLFlux2
from diffusers.pipelines.flux2.pipeline_flux2_klein import Flux2KleinPipeline
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from nowwam.keys import IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY
from nowwam.modules.encoders import (
    Flux2LatentEncoder,
    LatentEncoderModule,
    ZImageLatentEncoder,
    concat_cameras,
    to_signed_pixels,
)


@pytest.fixture(scope="module")
def flux2() -> Flux2LatentEncoder:
    return Flux2LatentEncoder.tiny()


@pytest.fixture(scope="module")
def zimage() -> ZImageLatentEncoder:
    return ZImageLatentEncoder.tiny()


def _pixels(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _uint8(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


# -- concat_cameras -------------------------------------------------------------
class TestConcatCameras:
    def test_shape_range_and_layout(self):
        agent = _uint8(2, 3, 256, 256, seed=1)
        wrist = _uint8(2, 3, 128, 160, seed=2)
        out = concat_cameras(agent, wrist)
        assert out.shape == (2, 3, 224, 448) and out.dtype == torch.float32
        assert out.min() >= -1 and out.max() <= 1
        ref_agent = F.interpolate(agent.float() / 255, size=(224, 224), mode="bilinear", antialias=True) * 2 - 1
        ref_wrist = F.interpolate(wrist.float() / 255, size=(224, 224), mode="bilinear", antialias=True) * 2 - 1
        torch.testing.assert_close(out[..., :224], ref_agent.clamp(-1, 1))
        torch.testing.assert_close(out[..., 224:], ref_wrist.clamp(-1, 1))

    def test_antialiased(self):
        # Vertical stripes of period 2 almost vanish with antialiasing and survive without it.
        stripes = torch.zeros(1, 3, 256, 256, dtype=torch.uint8)
        stripes[..., ::2] = 255
        out = concat_cameras(stripes, stripes, size=100)
        aliased = F.interpolate(stripes.float() / 255, size=(100, 100), mode="bilinear", antialias=False) * 2 - 1
        assert out[..., :100].std() < 0.1 < aliased.std()

    def test_uint8_and_unit_float_agree(self):
        agent, wrist = _uint8(3, 3, 64, 64, seed=3), _uint8(3, 3, 64, 64, seed=4)
        a = concat_cameras(agent, wrist, size=32)
        b = concat_cameras(agent.float() / 255, wrist.float() / 255, size=32)
        torch.testing.assert_close(a, b)

    def test_no_resize_is_exact(self):
        agent, wrist = _uint8(1, 3, 224, 224, seed=5), _uint8(1, 3, 224, 224, seed=6)
        out = concat_cameras(agent, wrist)
        assert torch.equal(out, torch.cat([agent, wrist], -1).float() / 255 * 2 - 1)

    def test_any_batch_rank(self):
        agent, wrist = _uint8(2, 4, 3, 40, 40), _uint8(2, 4, 3, 40, 40, seed=1)
        out = concat_cameras(agent, wrist, size=16)
        assert out.shape == (2, 4, 3, 16, 32)
        torch.testing.assert_close(out[1, 2], concat_cameras(agent[1, 2], wrist[1, 2], size=16))

    @pytest.mark.parametrize(
        "agent, wrist, exc, match",
        [
            (torch.zeros(8, 8, dtype=torch.uint8), torch.zeros(8, 8, dtype=torch.uint8), ValueError, "shape"),
            (torch.zeros(1, 4, 8, 8, dtype=torch.uint8), torch.zeros(1, 4, 8, 8, dtype=torch.uint8), ValueError, "3 colour"),
            (torch.zeros(1, 3, 8, 8, dtype=torch.int64), torch.zeros(1, 3, 8, 8, dtype=torch.int64), TypeError, "int64"),
            (torch.zeros(1, 3, 8, 8, dtype=torch.bool), torch.zeros(1, 3, 8, 8, dtype=torch.bool), TypeError, "bool"),
            (torch.zeros(2, 3, 8, 8, dtype=torch.uint8), torch.zeros(3, 3, 8, 8, dtype=torch.uint8), ValueError, "batch"),
            (torch.full((1, 3, 8, 8), 255.0), torch.zeros(1, 3, 8, 8), ValueError, r"\[0, 1\]"),
            (torch.full((1, 3, 8, 8), float("nan")), torch.zeros(1, 3, 8, 8), ValueError, "NaN"),
            (torch.zeros(1, 3, 8, 8).numpy(), torch.zeros(1, 3, 8, 8), TypeError, "Tensor"),
        ],
    )
    def test_errors(self, agent, wrist, exc, match):
        with pytest.raises(exc, match=match):
            concat_cameras(agent, wrist, size=8)

    def test_bad_size(self):
        with pytest.raises(ValueError, match="size"):
            concat_cameras(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8), size=0)

    def test_to_signed_pixels(self):
        img = _uint8(2, 3, 5, 7)
        assert torch.equal(to_signed_pixels(img), img.float() / 255 * 2 - 1)
        with pytest.raises(ValueError, match="colour"):
            to_signed_pixels(torch.zeros(2, 5, 7))


# -- FLUX.2 -----------------------------------------------------------------------
class TestFlux2LatentEncoder:
    def test_shape_contract_224x448(self, flux2):
        assert flux2.latent_channels == 32
        assert flux2.out_channels == flux2.latent_channels_out == 128
        assert flux2.downsample == 16 and flux2.vae_downsample == 8
        with torch.no_grad():
            z = flux2.encode(_pixels(1, 3, 224, 448))
        assert z.shape == (1, 128, 14, 28)  # 392 backbone tokens
        assert flux2.latent_shape(224, 448) == (128, 14, 28)

    def test_matches_pipeline_encode(self, flux2):
        x = _pixels(2, 3, 32, 48, seed=1)
        # Run diffusers' own _encode_vae_image on a stand-in pipeline holding our VAE.
        fake = SimpleNamespace(vae=flux2.vae, _patchify_latents=Flux2KleinPipeline._patchify_latents)
        with torch.no_grad():
            ref = Flux2KleinPipeline._encode_vae_image(fake, x, generator=None)
            out = flux2.encode(x)
        assert out.shape == (2, 128, 2, 3)
        torch.testing.assert_close(out, ref, rtol=0, atol=0)

    def test_batchnorm_stats_are_used(self):
        enc = Flux2LatentEncoder.tiny()
        assert not torch.allclose(enc.vae.bn.running_mean, torch.zeros(128))  # tiny makes them non-trivial
        x = _pixels(1, 3, 16, 16)
        with torch.no_grad():
            before = enc.encode(x)
            enc.vae.bn.running_mean += 1.0
            after = enc.encode(x)
        std = torch.sqrt(enc.vae.bn.running_var + enc.vae.config.batch_norm_eps).view(1, -1, 1, 1)
        torch.testing.assert_close(before - after, 1.0 / std.expand_as(before))

    def test_patchify_matches_diffusers_and_inverts(self):
        z = torch.randn(2, 8, 6, 10)
        p = Flux2LatentEncoder.patchify(z)
        assert torch.equal(p, Flux2KleinPipeline._patchify_latents(z))
        assert torch.equal(Flux2LatentEncoder.unpatchify(p), z)
        assert torch.equal(Flux2KleinPipeline._unpatchify_latents(p), z)

    def test_decode_round_trip_and_matches_pipeline(self, flux2):
        x = _pixels(2, 3, 32, 64, seed=2)
        with torch.no_grad():
            z = flux2.encode(x)
            y = flux2.decode(z)
            bn = flux2.vae.bn
            std = torch.sqrt(bn.running_var.view(1, -1, 1, 1) + flux2.vae.config.batch_norm_eps)
            raw = Flux2KleinPipeline._unpatchify_latents(z * std + bn.running_mean.view(1, -1, 1, 1))
            ref = flux2.vae.decode(raw).sample
        assert y.shape == x.shape
        torch.testing.assert_close(y, ref)

    def test_deterministic(self, flux2):
        x = _pixels(2, 3, 16, 32, seed=3)
        with torch.no_grad():
            assert torch.equal(flux2.encode(x), flux2.encode(x))
            other = Flux2LatentEncoder.tiny(seed=0).encode(x)
            different = Flux2LatentEncoder.tiny(seed=1).encode(x)
        assert torch.equal(flux2.encode(x).detach(), other)
        assert not torch.allclose(other, different)

    def test_save_and_from_pretrained(self, flux2, tmp_path):
        x = _pixels(1, 3, 32, 32, seed=4)
        flux2.vae.save_pretrained(tmp_path / "pipe" / "vae")  # diffusers' own layout
        loaded = Flux2LatentEncoder.from_pretrained(tmp_path / "pipe")
        assert isinstance(loaded.vae, AutoencoderKLFlux2)
        torch.testing.assert_close(loaded.vae.bn.running_var, flux2.vae.bn.running_var, rtol=0, atol=0)
        with torch.no_grad():
            torch.testing.assert_close(loaded.encode(x), flux2.encode(x), rtol=0, atol=0)
        folder = flux2.save_pretrained(tmp_path / "flat", subfolder=None)
        again = Flux2LatentEncoder.from_pretrained(folder, subfolder=None)
        with torch.no_grad():
            z = flux2.encode(x)
            torch.testing.assert_close(again.decode(z), flux2.decode(z), rtol=0, atol=0)

    def test_from_pretrained_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="config.json"):
            Flux2LatentEncoder.from_pretrained(tmp_path / "nothing")
        (tmp_path / "pipe").mkdir()
        with pytest.raises(FileNotFoundError, match="vae"):
            Flux2LatentEncoder.from_pretrained(tmp_path / "pipe")

    def test_tiny_overrides(self):
        enc = Flux2LatentEncoder.tiny(latent_channels=4)
        assert enc.out_channels == 16
        with torch.no_grad():
            assert enc.encode(_pixels(1, 3, 16, 32)).shape == (1, 16, 1, 2)
        with pytest.raises(ValueError, match="not_an_option"):
            Flux2LatentEncoder.tiny(not_an_option=1)

    def test_errors(self, flux2):
        with pytest.raises(TypeError, match="float"):
            flux2.encode(torch.zeros(1, 3, 16, 16, dtype=torch.uint8))
        with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
            flux2.encode(torch.zeros(3, 16, 16))
        with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
            flux2.encode(torch.zeros(1, 4, 16, 16))
        with pytest.raises(ValueError, match="multiples of 16"):
            flux2.encode(torch.zeros(1, 3, 16, 24))
        with pytest.raises(ValueError, match="128"):
            flux2.decode(torch.zeros(1, 32, 2, 2))
        with pytest.raises(TypeError, match="AutoencoderKLFlux2"):
            Flux2LatentEncoder(AutoencoderKL())


# -- Z-Image ----------------------------------------------------------------------
class TestZImageLatentEncoder:
    def test_shape_contract_224x448(self, zimage):
        assert zimage.out_channels == zimage.latent_channels_out == 16 and zimage.downsample == 8
        with torch.no_grad():
            z = zimage.encode(_pixels(1, 3, 224, 448))
        assert z.shape == (1, 16, 28, 56)

    def test_matches_pipeline_convention(self, zimage):
        x = _pixels(2, 3, 16, 24, seed=1)
        cfg = zimage.vae.config
        assert (cfg.scaling_factor, cfg.shift_factor) == (0.3611, 0.1159)
        with torch.no_grad():
            mode = zimage.vae.encode(x).latent_dist.mode()
            z = zimage.encode(x)
            torch.testing.assert_close(z, (mode - cfg.shift_factor) * cfg.scaling_factor)
            y = zimage.decode(z)
            torch.testing.assert_close(y, zimage.vae.decode(z / cfg.scaling_factor + cfg.shift_factor).sample)
        assert y.shape == x.shape

    def test_no_shift_factor_means_zero(self):
        enc = ZImageLatentEncoder.tiny(shift_factor=None, scaling_factor=2.0)
        x = _pixels(1, 3, 16, 16)
        with torch.no_grad():
            torch.testing.assert_close(enc.encode(x), enc.vae.encode(x).latent_dist.mode() * 2.0)

    def test_deterministic_and_seeded(self, zimage):
        x = _pixels(1, 3, 16, 16, seed=2)
        with torch.no_grad():
            assert torch.equal(zimage.encode(x), zimage.encode(x))
            assert not torch.allclose(zimage.encode(x), ZImageLatentEncoder.tiny(seed=3).encode(x))

    def test_save_and_from_pretrained(self, zimage, tmp_path):
        zimage.save_pretrained(tmp_path)
        assert (tmp_path / "vae" / "config.json").is_file()
        loaded = ZImageLatentEncoder.from_pretrained(tmp_path)
        assert isinstance(loaded.vae, AutoencoderKL)
        assert loaded.shift_factor == zimage.shift_factor and loaded.scaling_factor == zimage.scaling_factor
        x = _pixels(1, 3, 16, 32, seed=3)
        with torch.no_grad():
            torch.testing.assert_close(loaded.encode(x), zimage.encode(x), rtol=0, atol=0)

    def test_errors(self, zimage):
        with pytest.raises(ValueError, match="multiples of 8"):
            zimage.encode(torch.zeros(1, 3, 12, 16))
        with pytest.raises(ValueError, match="16"):
            zimage.decode(torch.zeros(1, 128, 2, 2))
        with pytest.raises(TypeError, match="AutoencoderKL"):
            ZImageLatentEncoder(torch.nn.Linear(2, 2))


# -- TensorDict module ----------------------------------------------------------
class TestLatentEncoderModule:
    def test_two_cameras(self, flux2):
        module = LatentEncoderModule(flux2, size=32)
        assert module.in_keys == [IMAGE_KEY, WRIST_IMAGE_KEY] and module.out_keys == [LATENT_KEY]
        agent, wrist = _uint8(2, 3, 48, 48, seed=1), _uint8(2, 3, 40, 40, seed=2)
        td = TensorDict({IMAGE_KEY: agent, WRIST_IMAGE_KEY: wrist}, batch_size=[2])
        out = module(td)
        with torch.no_grad():
            ref = flux2.encode(concat_cameras(agent, wrist, size=32))
        torch.testing.assert_close(out[LATENT_KEY], ref)
        assert out[LATENT_KEY].shape == (2, 128, 2, 4)

    def test_batch_rank_and_sequential(self, zimage):
        module = LatentEncoderModule(zimage, size=16)
        agent, wrist = _uint8(2, 3, 3, 24, 24, seed=3), _uint8(2, 3, 3, 24, 24, seed=4)
        td = TensorDict({IMAGE_KEY: agent, WRIST_IMAGE_KEY: wrist}, batch_size=[2, 3])
        out = TensorDictSequential(module)(td)
        assert out[LATENT_KEY].shape == (2, 3, 16, 2, 4)
        with torch.no_grad():
            torch.testing.assert_close(out[LATENT_KEY][1, 2], zimage.encode(concat_cameras(agent[1, 2:], wrist[1, 2:], 16))[0])

    def test_single_preconcatenated_image(self, flux2):
        module = LatentEncoderModule(flux2, wrist_image_key=None)
        assert module.in_keys == [IMAGE_KEY]
        img = _uint8(1, 3, 16, 32, seed=5)
        out = module(TensorDict({IMAGE_KEY: img}, batch_size=[1]))
        with torch.no_grad():
            torch.testing.assert_close(out[LATENT_KEY], flux2.encode(img.float() / 255 * 2 - 1))

    def test_no_grad_by_default(self):
        enc = ZImageLatentEncoder.tiny()
        td = TensorDict({"img": _uint8(1, 3, 16, 16)}, batch_size=[1])
        frozen = LatentEncoderModule(enc, "img", None, "z")(td.clone())
        assert not frozen["z"].requires_grad
        trained = LatentEncoderModule(enc, "img", None, "z", trainable=True)(td.clone())
        assert trained["z"].requires_grad
        trained["z"].sum().backward()
        assert enc.vae.encoder.conv_in.weight.grad is not None

    def test_missing_key(self, flux2):
        module = LatentEncoderModule(flux2, size=16)
        td = TensorDict({IMAGE_KEY: _uint8(1, 3, 16, 16)}, batch_size=[1])
        with pytest.raises(KeyError, match="wrist_image"):
            module(td)

    def test_bad_options(self, flux2):
        with pytest.raises(TypeError, match="encode"):
            LatentEncoderModule(torch.nn.Linear(2, 2))
        with pytest.raises(ValueError, match="size"):
            LatentEncoderModule(flux2, size=-1)
