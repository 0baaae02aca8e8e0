"""Bad arguments and inputs of the model, loss and noiser fail early with a message naming them."""
import math

import pytest
import torch

from nowwam.modules import NowWAM
from nowwam.modules.noiser import FlowNoiser
from nowwam.objectives import NowWAMLoss
from tests.conftest import make_batch


@pytest.mark.parametrize("kwargs, match", [
    ({"shift": math.nan}, "shift must be a finite number > 0"),
    ({"lambda_vis": math.nan}, "loss weights must be finite"),
    ({"lambda_act": math.inf}, "loss weights must be finite"),
])
def test_loss_rejects_nan_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NowWAMLoss(NowWAM.tiny(chunk_size=4), **kwargs)


def test_noiser_rejects_nan_shift_and_sigma_with_shift():
    with pytest.raises(ValueError, match="finite number > 0"):
        FlowNoiser(shift=math.nan)
    with pytest.raises(ValueError, match="not both"):
        FlowNoiser(shift=2.0, sigma=0.5)
    assert FlowNoiser(sigma=0.5).fixed_sigma == 0.5


@pytest.mark.parametrize("kwargs", [{"chunk_size": -1}, {"chunk_size": 0}, {"action_dim": 0}, {"expert_width": 0}])
def test_model_rejects_bad_sizes(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=f"{name} must be an int >= 1"):
        NowWAM.tiny(**kwargs)


def test_uint8_latent_and_empty_batch_fail_with_a_clear_message():
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model)
    batch = make_batch(model)
    batch["observation", "latent"] = (batch["observation", "latent"] * 10).clamp(0, 255).to(torch.uint8)
    with pytest.raises(TypeError, match="latent at key .* must be floating point, got torch.uint8"):
        loss(batch)
    with pytest.raises(ValueError, match="batch is empty"):
        loss(make_batch(model)[:0])
    lat = batch["observation", "latent"]
    with pytest.raises(TypeError, match="floating-point latent"):
        model.act(lat, batch["observation", "text_embeds"], batch["observation", "text_mask"],
                  batch["observation", "state"])
