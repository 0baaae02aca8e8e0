"""Mixed embodiments: the model reads the state mask, so padded state dims cannot change the loss or the actions."""
import torch

from nowwam.keys import STATE_DIM_MASK_KEY
from nowwam.modules import NowWAM
from nowwam.modules.policy import NowWAMActor
from nowwam.objectives import NowWAMLoss
from tests.conftest import make_batch


def _model(**kwargs):
    model = NowWAM.tiny(state_dim=8, **kwargs)
    with torch.no_grad():  # zero-initialised outputs (adaLN-zero) make a fresh model ignore its inputs: fill them
        for p in model.parameters():
            if not p.any():
                p.normal_(std=0.2)
    return model


def _loss(model, batch, seed=0):
    loss = NowWAMLoss(model)
    loss.set_generator(torch.Generator().manual_seed(seed))
    return loss(batch)["loss_action"]


def test_a_masked_state_dim_does_not_reach_the_model():
    model = _model()
    batch = make_batch(model, batch=2)
    mask = torch.ones(2, 8, dtype=torch.bool)
    mask[0, 5:] = False  # the first sample's embodiment has a 5-dim state, padded to 8
    batch.set(STATE_DIM_MASK_KEY, mask)
    base = _loss(model, batch)
    other = batch.clone()
    other["observation", "state"][0, 5:] = 7.0  # what normalising its zero padding could give
    torch.testing.assert_close(_loss(model, other), base, rtol=0, atol=0)
    unmasked = other.clone().exclude(STATE_DIM_MASK_KEY)
    assert not torch.equal(_loss(model, unmasked), base)  # without the mask the padding leaks in


def test_the_actor_reads_the_mask_too():
    model = _model().eval()
    batch = make_batch(model, batch=1)[0]
    batch.set(STATE_DIM_MASK_KEY, torch.tensor([True] * 5 + [False] * 3))
    actor = NowWAMActor(model, generator=torch.Generator().manual_seed(0))
    first = actor(batch.clone())["vla_action", "chunk"]
    changed = batch.clone()
    changed["observation", "state"][5:] = -3.0
    actor.generator.manual_seed(0)
    torch.testing.assert_close(actor(changed)["vla_action", "chunk"], first, rtol=0, atol=0)
    actor.generator.manual_seed(0)
    assert not torch.equal(actor(changed.exclude(STATE_DIM_MASK_KEY))["vla_action", "chunk"], first)
