"""Issue 24 item 7: ``NowWAMLoss`` as TorchRL users expect: ``out_keys`` says what ``forward`` returns (and follows
``visual_loss``), ``select_out_keys`` filters it, and ``torch.vmap`` over the loss works."""
import pytest
import torch

from nowwam.modules import NowWAM
from nowwam.objectives import NowWAMLoss
from nowwam.value_checks import value_checks
from tests.conftest import make_batch


@pytest.mark.parametrize("visual_loss", [True, False])
def test_out_keys_are_exactly_what_forward_returns(visual_loss):
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model, visual_loss=visual_loss)
    out = loss(make_batch(model))
    assert sorted(out.keys()) == sorted(loss.out_keys)
    assert ("loss_denoise" in loss.out_keys) is visual_loss and ("denoise_mse" in loss.out_keys) is visual_loss


def test_select_out_keys_filters_the_output_and_reset_restores_it():
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model, visual_loss=False)
    loss.select_out_keys("loss_action")
    assert list(loss(make_batch(model)).keys()) == ["loss_action"]
    loss.reset_out_keys()
    assert sorted(loss(make_batch(model)).keys()) == ["action_mse", "loss_action", "sigma_mean"]
    with pytest.raises(ValueError, match="loss_denoise"):
        loss.select_out_keys("loss_denoise")  # not advertised without the visual loss
    assert NowWAMLoss(model).out_keys == ["loss_action", "loss_denoise", "sigma_mean", "denoise_mse", "action_mse"]


def _pre_noised(loss, td):
    """A batch carrying both noisers' outputs (apply_noiser=False): the loss itself draws nothing."""
    return loss.action_noiser(loss.visual_noiser(td.clone()))


@pytest.mark.parametrize("checks", [True, False])
def test_vmap_over_the_loss_equals_the_loss_of_each_slice(checks):
    torch.manual_seed(0)
    model = NowWAM.tiny(chunk_size=4).eval()
    drawing = NowWAMLoss(model, generator=torch.Generator().manual_seed(1))
    batches = torch.stack([_pre_noised(drawing, make_batch(model)) for _ in range(2)], 0)
    loss = NowWAMLoss(model, apply_noiser=False)
    with value_checks(checks):  # the data-dependent checks cannot run under vmap: the loss skips them there
        batched = torch.vmap(loss, randomness=loss.vmap_randomness)(batches)
    assert batched.batch_size == (2,)
    for i in range(2):
        torch.testing.assert_close(batched["loss_action"][i], loss(batches[i])["loss_action"])
        torch.testing.assert_close(batched["loss_denoise"][i], loss(batches[i])["loss_denoise"])


def test_vmap_draws_independent_noise_per_slice_with_the_losses_own_randomness_mode():
    torch.manual_seed(0)
    model = NowWAM.tiny(chunk_size=4)
    loss = NowWAMLoss(model)
    assert loss.vmap_randomness == "different"  # it draws noise: vmap's default "error" mode would refuse
    td = make_batch(model)
    out = torch.vmap(loss, randomness=loss.vmap_randomness)(torch.stack([td, td], 0))
    assert out["sigma_mean"][0] != out["sigma_mean"][1]
    total = (out["loss_action"] + out["loss_denoise"]).sum()
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    loss.set_vmap_randomness("same")  # TorchRL's setter works (LossModule's default raises NotImplementedError)
    assert loss.vmap_randomness == "same"


def test_a_nan_is_still_refused_outside_vmap():
    model = NowWAM.tiny(chunk_size=4)
    td = make_batch(model)
    td["observation", "latent"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="latent"):
        NowWAMLoss(model)(td)
