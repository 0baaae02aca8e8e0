"""The bell-shaped weighting of the flow head's loss in t (the authors' RoboCasa setting)."""
import torch

from nowwam.modules import NowWAM
from nowwam.modules.action_heads import FlowMatchingHead, bell_weight, make_action_head
from nowwam.objectives import NowWAMLoss


def _authors_weight(sigma: torch.Tensor, shift: float) -> torch.Tensor:
    # github xmz111/NowWAM, WanContinuousFlowMatchScheduler.training_weight, from its description: a bell over
    # the shifted timestep t = 1000 sigma, y = exp(-2 ((t - 500) / 1000)^2), minus its minimum and divided by
    # its mean over their grid (u = 1, 0.999, ..., 0.001, shifted)
    grid = torch.arange(1000, 0, -1, dtype=torch.float64) / 1000
    t_grid = 1000 * shift * grid / (1 + (shift - 1) * grid)
    y = lambda t: torch.exp(-2 * ((t - 500) / 1000) ** 2)  # noqa: E731
    y_min = y(t_grid).min()
    norm = (y(t_grid) - y_min).mean()
    return ((y(1000 * sigma.double()) - y_min) / (norm + 1e-10)).float()


def test_bell_is_the_authors_weight_over_the_shifted_sigma():
    sigma = torch.linspace(0, 1, 2001)
    for shift in (5.0, 1.0, 3.0):
        assert torch.allclose(bell_weight(sigma, shift), _authors_weight(sigma, shift), atol=1e-5), shift
    w = bell_weight(sigma, 5.0)
    assert w.argmax().item() == 1000  # peaks at sigma = 0.5 (not at 5/6, where u = 1/2 lands)
    assert bell_weight(torch.tensor([0.5]), 5.0) > bell_weight(torch.tensor([5 / 6]), 5.0)
    # mean one over the training draw sigma = shift(u) with u uniform
    u = torch.rand(200_000, generator=torch.Generator().manual_seed(0))
    assert abs(bell_weight(5 * u / (1 + 4 * u), 5.0).mean().item() - 1.0) < 0.01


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
