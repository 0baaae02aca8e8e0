"""The bell-shaped weighting of the flow head's loss in t (the authors' RoboCasa setting)."""
import torch

from nowwam.modules import NowWAM
from nowwam.modules.action_heads import FlowMatchingHead, bell_weight, make_action_head
from nowwam.objectives import NowWAMLoss


def test_bell_is_peaked_mean_one_and_follows_the_shift():
    u = torch.linspace(0, 1, 2001)
    w = bell_weight(u)
    assert abs(w.mean().item() - 1.0) < 1e-2 and w.argmax().item() == 1000 and w[0] == 0 and w[-1] == 0
    assert torch.all(w[:1000].diff() >= 0) and torch.all(w[1000:].diff() <= 0)  # one bump
    # with shift 5 the bump sits at the sigma that u = 1/2 maps to (5/6), not at sigma = 1/2
    sigma = 5 * u / (1 + 4 * u)
    assert torch.allclose(bell_weight(sigma, 5.0), w, atol=1e-5)
    assert bell_weight(torch.tensor([5 / 6]), 5.0) > bell_weight(torch.tensor([0.5]), 5.0)


def test_head_weights_the_action_loss():
    plain, bell = FlowMatchingHead(4, 5.0), make_action_head("flow", num_steps=4, shift=5.0, loss_weighting="bell")
    sigma = torch.tensor([0.1, 0.83, 0.99])
    assert plain.loss_weight(sigma) is None
    assert torch.equal(bell.loss_weight(sigma), bell_weight(sigma, 5.0))
    try:
        FlowMatchingHead(loss_weighting="cosine")
    except ValueError as err:
        assert "loss_weighting" in str(err)
    else:
        raise AssertionError("unknown weighting accepted")


def test_loss_uses_the_weights(monkeypatch):
    from tests.conftest import make_batch

    model = NowWAM.tiny(head="flow", head_kwargs={"num_steps": 4, "shift": 5.0, "loss_weighting": "bell"}, chunk_size=4)
    batch = make_batch(model)
    loss = NowWAMLoss(model, generator=torch.Generator().manual_seed(0))
    weighted = loss(batch)["loss_action"]
    monkeypatch.setattr(model.head, "loss_weighting", "none")
    loss.generator = None
    plain = NowWAMLoss(model, generator=torch.Generator().manual_seed(0))(batch)["loss_action"]
    assert torch.isfinite(weighted) and not torch.allclose(weighted, plain)
