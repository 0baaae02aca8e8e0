"""Pocket DiT: rectified-flow text-to-image training lowers the held-out loss."""
import pytest
import torch

from nowwam.modules.backbones import Flux2Backbone
from nowwam.modules.encoders import Qwen3TextEncoder
from nowwam.pocket.t2i import T2IConfig, make_transformer, sample_latents, train_t2i


def test_training_lowers_held_out_flow_loss_and_samples():
    g = torch.Generator().manual_seed(0)
    captions = ["open the top drawer of the cabinet", "put the ketchup in the basket", "turn on the stove"]
    prototypes = 2 * torch.randn(3, 8, 2, 4, generator=g)  # one latent "scene" per caption
    task = torch.arange(60) % 3
    latents = prototypes[task] + 0.1 * torch.randn(60, 8, 2, 4, generator=g)
    text_enc = Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=24)
    text, mask = text_enc.encode(captions)
    cfg = T2IConfig(num_attention_heads=2, batch_size=16, lr=3e-3, minutes=0, max_steps=60, eval_every=20)
    backbone = Flux2Backbone(make_transformer(cfg, in_channels=8, text_dim=text_enc.embed_dim), state_dim=None)
    null_text, null_mask = text_enc.encode([""])
    report = train_t2i(backbone, latents, task, text, mask, torch.arange(48, 60), cfg, null_text=null_text,
                       null_mask=null_mask, progress=False)
    assert report["steps"] == 60 and report["best_step"] > 0
    assert report["held_out_loss_best"] < 0.8 * report["held_out_loss_initial"]
    z = sample_latents(backbone, text, mask, (8, 2, 4), steps=4, generator=g)
    assert z.shape == (3, 8, 2, 4) and torch.isfinite(z).all()
    guided = sample_latents(backbone, text, mask, (8, 2, 4), steps=4, generator=torch.Generator().manual_seed(0),
                            guidance_scale=3.0, null_text=null_text, null_mask=null_mask)
    plain = sample_latents(backbone, text, mask, (8, 2, 4), steps=4, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(guided).all() and not torch.allclose(guided, plain)


def test_caption_dropout_needs_the_empty_caption():
    cfg = T2IConfig(num_attention_heads=2, batch_size=4, minutes=0, max_steps=2, caption_dropout=0.2)
    backbone = Flux2Backbone(make_transformer(cfg, in_channels=8, text_dim=16), state_dim=None)
    z, text, mask = torch.randn(8, 8, 2, 2), torch.randn(2, 3, 16), torch.ones(2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="empty caption"):
        train_t2i(backbone, z, torch.arange(8) % 2, text, mask, torch.arange(6, 8), cfg, progress=False)
    with pytest.raises(ValueError, match="null_text"):
        sample_latents(backbone, text, mask, (8, 2, 2), steps=2, guidance_scale=2.0)


def test_a_caption_conditioned_prior_scores_best_with_its_own_caption():
    # scenes that only the caption tells apart: after training, the right caption's held-out loss is below the
    # empty caption's and another task's (the check the build records as caption_use)
    from nowwam.pocket.build import caption_use

    g = torch.Generator().manual_seed(0)
    prototypes = 2 * torch.randn(3, 8, 2, 4, generator=g)
    task = torch.arange(90) % 3
    latents = prototypes[task] + 0.05 * torch.randn(90, 8, 2, 4, generator=g)
    text_enc = Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=24)
    text, mask = text_enc.encode(["open the top drawer", "put the ketchup in the basket", "turn on the stove"])
    null_text, null_mask = text_enc.encode([""])
    cfg = T2IConfig(num_attention_heads=2, batch_size=32, lr=3e-3, minutes=0, max_steps=150, eval_every=50)
    backbone = Flux2Backbone(make_transformer(cfg, in_channels=8, text_dim=text_enc.embed_dim), state_dim=None)
    train_t2i(backbone, latents, task, text, mask, torch.arange(72, 90), cfg, null_text=null_text,
              null_mask=null_mask, progress=False)
    use = caption_use(backbone, latents[72:], task[72:], text, mask, null_text, null_mask, seed=1)
    assert use["held_out_loss_captioned"] < use["held_out_loss_null"]
    assert use["held_out_loss_captioned"] < use["held_out_loss_wrong_caption"]


@pytest.mark.parametrize("bad", [dict(minutes=0, max_steps=None), dict(max_steps=-1), dict(attention_head_dim=8),
                                 dict(caption_dropout=1.0), dict(caption_dropout=-0.1), dict(guidance_scale=-1.0)])
def test_bad_config_is_refused(bad):
    with pytest.raises(ValueError, match="T2IConfig"):
        T2IConfig(**bad)



def test_the_pocket_trainer_uses_the_library_flow_maths():
    # one flow-maths module: the pocket's loss and sampler are nowwam.modules.flow's trajectory and Euler steps
    from types import SimpleNamespace

    from nowwam.modules.flow import interpolate, velocity_target
    from nowwam.pocket.t2i import flow_loss

    class Constant:
        def __call__(self, x, text, mask, sigma):
            return SimpleNamespace(velocity=torch.full_like(x, 0.5))

    g = torch.Generator().manual_seed(0)
    z, noise, sigma = torch.randn(3, 2, 1, 1, generator=g), torch.randn(3, 2, 1, 1, generator=g), torch.rand(3, generator=g)
    want = torch.nn.functional.mse_loss(torch.full_like(z, 0.5), velocity_target(z, noise))
    assert torch.equal(flow_loss(Constant(), z, None, None, sigma, noise), want)
    assert torch.equal(interpolate(z, noise, sigma), (1 - sigma.view(-1, 1, 1, 1)) * z + sigma.view(-1, 1, 1, 1) * noise)
    # Euler from sigma 1 to 0 with a constant velocity v ends at x1 - v
    x1 = torch.randn((2, 2, 1, 1), generator=torch.Generator().manual_seed(1))
    out = sample_latents(Constant(), torch.zeros(2, 1, 1), None, (2, 1, 1), steps=3, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(out, x1 - 0.5)
