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
    report = train_t2i(backbone, latents, task, text, mask, torch.arange(48, 60), cfg, progress=False)
    assert report["steps"] == 60 and report["best_step"] > 0
    assert report["held_out_loss_best"] < 0.8 * report["held_out_loss_initial"]
    z = sample_latents(backbone, text, mask, (8, 2, 4), steps=4, generator=g)
    assert z.shape == (3, 8, 2, 4) and torch.isfinite(z).all()


@pytest.mark.parametrize("bad", [dict(minutes=0, max_steps=None), dict(max_steps=-1), dict(attention_head_dim=8)])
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
