"""The actor and the training step compile with fullgraph=True; value checks still guard the compiled actor."""
import pytest
import torch
from tensordict import TensorDict

from nowwam.modules import NowWAM
from nowwam.modules.checks import value_checks
from nowwam.modules.policy import NowWAMActor
from nowwam.objectives import NowWAMLoss
from tests.conftest import make_batch


def _obs(batch=2):
    return TensorDict({"observation": {
        "latent": torch.randn(batch, 128, 2, 4), "state": torch.randn(batch, 8),
        "text_embeds": torch.randn(batch, 5, 48), "text_mask": torch.ones(batch, 5, dtype=torch.bool)}}, [batch])


def test_actor_compiles_fullgraph_and_matches_eager():
    torch._dynamo.reset()
    torch.manual_seed(0)
    model = NowWAM.tiny(head="flow", head_kwargs={"num_steps": 2}).eval()
    eager, compiled = NowWAMActor(model), NowWAMActor(model).compile(fullgraph=True, backend="eager")
    td = _obs()
    torch.manual_seed(1)
    expected = eager(td.clone())["vla_action", "chunk"]
    torch.manual_seed(1)
    got = compiled(td.clone())["vla_action", "chunk"]
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    # the checks left the graph but still run once per call: a NaN input is named, not propagated
    bad = td.clone()
    bad["observation", "latent"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="latent contains NaN"):
        compiled(bad)
    bad = td.clone()
    bad["observation", "text_mask"][1] = False
    with pytest.raises(ValueError, match="at least one valid text token"):
        compiled(bad)


def test_training_step_compiles_fullgraph():
    torch._dynamo.reset()
    torch.manual_seed(0)
    model = NowWAM.tiny(chunk_size=4)
    td = make_batch(model, with_target=True)
    generator_state = torch.get_rng_state()
    eager = NowWAMLoss(model)(td)
    eager_loss = eager["loss_action"] + eager["loss_denoise"]
    eager_grads = torch.autograd.grad(eager_loss, list(model.parameters()), allow_unused=True)
    torch.set_rng_state(generator_state)
    compiled_loss_module = torch.compile(NowWAMLoss(model), fullgraph=True, backend="eager")
    out = compiled_loss_module(td)
    loss = out["loss_action"] + out["loss_denoise"]
    grads = torch.autograd.grad(loss, list(model.parameters()), allow_unused=True)
    torch.testing.assert_close(loss, eager_loss, rtol=1e-4, atol=1e-6)
    for g, e in zip(grads, eager_grads):
        if e is not None:
            torch.testing.assert_close(g, e, rtol=1e-3, atol=1e-5)


def test_value_checks_can_be_turned_off_in_eager_code():
    model = NowWAM.tiny().eval()
    td = _obs(1)
    td["observation", "latent"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="latent contains NaN"):
        NowWAMActor(model)(td.clone())
    with value_checks(False):
        out = NowWAMActor(model)(td.clone())  # no check: the NaN propagates
    assert torch.isnan(out["vla_action", "chunk"]).any()
