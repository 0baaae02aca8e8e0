import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import ExplorationType, set_exploration_type

from nowwam.modules import NowWAM
from nowwam.objectives import NowWAMLoss, masked_action_mse
from tests.conftest import make_batch

VARIANTS = {
    "nowwam": dict(),
    "future": dict(visual_target="future", target_offset=16),
    "past": dict(visual_target="past", target_offset=16),
    "separate_current": dict(visual_target="separate_current"),
    "uniform": dict(sigma_sampling="uniform"),
    "clean_only": dict(sigma_sampling="clean"),
    "no_visual_loss": dict(visual_loss=False),
}


def total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_loss_decreases_when_overfitting_tiny_batch(backbone_name, variant):
    torch.manual_seed(0)
    model = NowWAM.tiny(backbone_name, chunk_size=4)
    loss = NowWAMLoss(model, **VARIANTS[variant], generator=torch.Generator().manual_seed(0))
    td = make_batch(model, with_target=True)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(25):
        out = loss(td)
        opt.zero_grad()
        total(out).backward()
        opt.step()
        history.append((out["action_mse"].item(), out.get("denoise_mse", torch.tensor(0.0)).item()))
    act = [h[0] for h in history]
    assert sum(act[-5:]) / 5 < 0.5 * sum(act[:5]) / 5, act
    if loss.visual_loss and variant != "clean_only":
        vis = [h[1] for h in history]
        assert sum(vis[-5:]) / 5 < sum(vis[:5]) / 5, vis


def test_flow_head_overfits(backbone_name):
    model = NowWAM.tiny(backbone_name, chunk_size=4, head="flow", head_kwargs={"num_steps": 2, "shift": 5.0})
    loss = NowWAMLoss(model, generator=torch.Generator().manual_seed(0))
    td = make_batch(model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for i in range(25):
        out = loss(td)
        first = first if first is not None else out["action_mse"].item()
        opt.zero_grad()
        total(out).backward()
        opt.step()
    assert out["action_mse"].item() < first


def test_gradients_reach_backbone_and_expert(backbone_name):
    model = NowWAM.tiny(backbone_name, chunk_size=4)
    loss = NowWAMLoss(model)
    td = make_batch(model)
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    for _ in range(2):  # adaLN-zero gates open after the first step
        opt.zero_grad()
        total(loss(td)).backward()
        opt.step()
    opt.zero_grad()
    loss(td)["loss_action"].backward()  # the action loss alone must reach the backbone
    bb_grad = sum(p.grad.abs().sum() for p in model.backbone.parameters() if p.grad is not None)
    ex_grad = sum(p.grad.abs().sum() for p in model.expert.parameters() if p.grad is not None)
    assert bb_grad > 0 and ex_grad > 0
    assert model.backbone.state_proj.weight.grad.abs().sum() > 0


def test_masked_mse_ignores_padded_steps_and_invalid_dims():
    pred = torch.randn(2, 4, 3)
    target = torch.randn(2, 4, 3)
    pad = torch.tensor([[False, False, True, True], [False, False, False, False]])
    dims = torch.tensor([True, True, False])
    base = masked_action_mse(pred, target, pad, dims)
    t2 = target.clone()
    t2[0, 2:] += 100.0  # padded steps
    t2[:, :, 2] -= 50.0  # invalid dim
    assert torch.equal(base, masked_action_mse(pred, t2, pad, dims))
    t3 = target.clone()
    t3[0, 1, 0] += 1.0  # a valid entry does count
    assert masked_action_mse(pred, t3, pad, dims) != base
    # mean over valid dims, then valid steps, then samples
    err = (pred - target).pow(2)[..., :2].mean(-1)
    expected = (err[0, :2].mean() + err[1].mean()) / 2
    torch.testing.assert_close(base, expected)
    # a sample with no valid step is skipped rather than producing NaN
    all_pad = torch.ones(2, 4, dtype=torch.bool)
    all_pad[1] = False
    torch.testing.assert_close(masked_action_mse(pred, target, all_pad), (pred - target).pow(2)[1].mean())


def test_loss_respects_action_masks_from_batch():
    model = NowWAM.tiny(chunk_size=4)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    td = make_batch(model)
    td["action_is_pad"][0, 2:] = True
    td["action_dim_is_valid"] = torch.tensor([True] * 6 + [False]).expand(3, 7)
    a = NowWAMLoss(model, generator=gen())(td.clone())
    td2 = td.clone()
    td2["vla_action", "chunk"][0, 2:] = 9.0
    td2["vla_action", "chunk"][..., 6] = -9.0
    b = NowWAMLoss(model, generator=gen())(td2)
    torch.testing.assert_close(a["loss_action"], b["loss_action"])


def test_output_keys_weights_and_diagnostics():
    model = NowWAM.tiny(chunk_size=4)
    td = make_batch(model)
    out = NowWAMLoss(model, lambda_vis=0.5, lambda_act=1.0)(td)
    assert set(out.keys()) == {"loss_action", "loss_denoise", "sigma_mean", "denoise_mse", "action_mse"}
    torch.testing.assert_close(out["loss_denoise"], 0.5 * out["denoise_mse"])
    torch.testing.assert_close(out["loss_action"], out["action_mse"])
    assert not out["sigma_mean"].requires_grad
    no_vis = NowWAMLoss(model, visual_loss=False)(td)
    assert "loss_denoise" not in no_vis.keys()


def test_lambda_is_a_buffer_the_loss_reads():
    # the coefficients are buffers: set in place, they are what the loss uses and what a checkpoint carries
    loss = NowWAMLoss(NowWAM.tiny(chunk_size=4))
    loss.lambda_vis.fill_(0.25)
    assert float(loss.state_dict()["lambda_vis"]) == 0.25
    out = loss(make_batch(loss.model))
    torch.testing.assert_close(out["loss_denoise"], 0.25 * out["denoise_mse"])


def test_sigma_is_sampled_under_deterministic_exploration():
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model, sigma_sampling="uniform")
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        s = [loss(make_batch(model))["sigma_mean"].item() for _ in range(4)]
    assert len(set(s)) == 4


def test_noisers_in_replay_buffer_feed_the_loss():
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model, apply_noiser=False)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(8), batch_size=4, transform=Compose(loss.visual_noiser, loss.action_noiser)
    )
    rb.extend(make_batch(model, batch=3).expand(2, 3).reshape(6).clone())
    batch = rb.sample()
    assert torch.all(batch["action_noiser", "sigma"] == 1.0)  # regression head: pure noise in
    out = loss(batch)
    torch.testing.assert_close(out["sigma_mean"], batch["noiser", "sigma"].mean())
    with pytest.raises(KeyError, match="noiser output"):
        loss(make_batch(model))


@pytest.mark.parametrize("sampling", ["clean", "uniform"])
def test_precomputed_noise_keeps_the_sigma_option(sampling):
    """apply_noiser=False (the trainer noises each global batch with loss.visual_noiser): the ablations still hold."""
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model, sigma_sampling=sampling, apply_noiser=False)
    torch.manual_seed(0)
    batch = loss.action_noiser(loss.visual_noiser(make_batch(model, batch=64, valid=[3] * 64).clone()))
    sigma = batch["noiser", "sigma"]
    if sampling == "clean":
        assert torch.all(sigma == 0)
    else:  # uniform: about half the draws above 0.5; shifted with s = 0.25 puts ~80 % below 0.2
        assert 0.3 < (sigma > 0.5).float().mean() < 0.7
    out = loss(batch)
    torch.testing.assert_close(out["sigma_mean"], sigma.mean())


def test_set_keys_renames_inputs():
    model = NowWAM.tiny(chunk_size=4)
    td = make_batch(model)
    td.rename_key_(("vla_action", "chunk"), "my_chunk")
    loss = NowWAMLoss(model)
    with pytest.raises(KeyError, match=r"action.*set_keys"):
        loss(td)
    loss.set_keys(action="my_chunk")
    assert "my_chunk" in loss.in_keys
    loss(td)


def test_nan_and_shape_errors():
    model = NowWAM.tiny(chunk_size=4)
    td = make_batch(model)
    td["observation", "state"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="state.*NaN"):
        NowWAMLoss(model)(td)
    td = make_batch(model)
    td["vla_action", "chunk"] = torch.zeros(3, 5, 7)
    with pytest.raises(ValueError, match=r"\[B, 4, 7\]"):
        NowWAMLoss(model)(td)
    td = make_batch(model)
    assert "visual_target" not in td.keys()
    with pytest.raises(KeyError, match="future target latent"):
        NowWAMLoss(model, visual_target="future", target_offset=8)(td)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(visual_target="sideways"), "visual_target"),
        (dict(visual_target="future"), "target_offset"),
        (dict(visual_target="past", target_offset=0), "target_offset"),
        (dict(target_offset=4), "target_offset only applies"),
        (dict(sigma_sampling="gaussian"), "sigma_sampling"),
        (dict(sigma_sampling="uniform", shift=0.5), "shift"),
        (dict(visual_target="future", target_offset=16, visual_loss=False), "without a visual loss"),
        (dict(lambda_vis=-1.0), "weights"),
    ],
)
def test_invalid_options_fail_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NowWAMLoss(NowWAM.tiny(chunk_size=4), **kwargs)
