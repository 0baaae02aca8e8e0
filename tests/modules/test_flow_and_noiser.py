import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from nowwam.modules.flow import euler_sigmas, sample_sigma, shift_sigma
from nowwam.modules.noiser import FlowNoiser


def shifted_cdf(sigma: torch.Tensor, s: float) -> torch.Tensor:
    # invert sigma = s u / (1 + (s-1) u)  ->  u = sigma / (s - (s-1) sigma); u is uniform
    return sigma / (s - (s - 1) * sigma)


def ks_statistic(samples: torch.Tensor, cdf) -> float:
    x, _ = samples.sort()
    n = x.numel()
    f = cdf(x)
    upper = torch.arange(1, n + 1) / n - f
    lower = f - torch.arange(0, n) / n
    return float(torch.maximum(upper, lower).max())


@pytest.mark.parametrize("s", [0.25, 1.0, 3.0])
def test_sigma_distribution_matches_formula(s):
    n = 20000
    samples = sample_sigma((n,), s, generator=torch.Generator().manual_seed(1))
    crit = 1.63 / math.sqrt(n)  # KS critical value at alpha = 0.01
    assert ks_statistic(samples, lambda x: shifted_cdf(x, s)) < crit
    # the same test rejects a wrong shift, so it has power
    assert ks_statistic(samples, lambda x: shifted_cdf(x, s * 2)) > crit


def test_shift_moves_mass_to_low_noise():
    g = torch.Generator().manual_seed(0)
    low = sample_sigma((5000,), 0.25, generator=g).mean()
    uni = sample_sigma((5000,), 1.0, generator=g).mean()
    assert low < uni - 0.15
    assert abs(float(uni) - 0.5) < 0.02


def test_shift_sigma_endpoints_and_errors():
    assert shift_sigma(torch.tensor([0.0, 1.0]), 0.25).tolist() == [0.0, 1.0]
    with pytest.raises(ValueError, match="shift"):
        shift_sigma(torch.tensor([0.5]), 0.0)
    assert torch.all(euler_sigmas(3, 5.0)[:-1] > euler_sigmas(3, 5.0)[1:])


def _td(b=6):
    return TensorDict({"observation": {"latent": torch.randn(b, 4, 2, 2)}}, batch_size=[b])


def test_noiser_outputs_follow_flow_and_keep_clean_input():
    td = _td()
    clean = td["observation", "latent"].clone()
    FlowNoiser()(td)
    x = td["observation", "latent"]
    assert torch.equal(x, clean)
    sigma = td["noiser", "sigma"]
    eps = td["noiser", "noise"]
    assert sigma.shape == (6,)
    s = sigma.view(-1, 1, 1, 1)
    torch.testing.assert_close(td["noiser", "noisy"], (1 - s) * x + s * eps)
    torch.testing.assert_close(td["noiser", "target"], eps - x)


def test_noiser_generator_reproducible_and_options():
    a = FlowNoiser(generator=torch.Generator().manual_seed(3))(_td())
    b_td = _td()
    b_td["observation", "latent"] = a["observation", "latent"].clone()
    b = FlowNoiser(generator=torch.Generator().manual_seed(3))(b_td)
    assert torch.equal(a["noiser", "noisy"], b["noiser", "noisy"])
    clean = FlowNoiser.clean_only()(_td())
    assert torch.equal(clean["noiser", "noisy"], clean["observation", "latent"])
    assert torch.all(clean["noiser", "sigma"] == 0)
    fixed = FlowNoiser(sigma=0.7)(_td())
    assert torch.all(fixed["noiser", "sigma"] == 0.7)


def test_noiser_custom_keys_and_batch_dims():
    td = TensorDict({"a": torch.randn(2, 5, 3)}, batch_size=[2, 5])
    FlowNoiser(in_key="a", namespace=("flow", "a"))(td)
    assert td["flow", "a", "sigma"].shape == (2, 5)
    assert len(td["flow", "a", "sigma"].unique()) == 10


def test_noiser_in_replay_buffer_fresh_noise_each_sample():
    rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=16, transform=FlowNoiser())
    rb.extend(_td(16))
    s1, s2 = rb.sample(), rb.sample()
    assert "noiser" not in rb.storage[:].keys()  # storage keeps clean data only
    assert not torch.equal(s1["noiser", "sigma"].sort().values, s2["noiser", "sigma"].sort().values)


def test_noiser_samples_under_deterministic_mode_and_eval():
    noiser = FlowNoiser().eval()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        sig = noiser(_td(32))["noiser", "sigma"]
    assert sig.std() > 0.05 and (sig > 0).all()


def test_noiser_as_first_stage_of_sequential():
    net = TensorDictModule(lambda x: x * 2, in_keys=[("noiser", "noisy")], out_keys=["pred"])
    seq = TensorDictSequential(FlowNoiser(), net)
    out = seq(_td())
    torch.testing.assert_close(out["pred"], out["noiser", "noisy"] * 2)


def test_noiser_in_env_passes_specs():
    env = TransformedEnv(ToyVLAEnv(batch_size=[2]), FlowNoiser(in_key=("observation", "state")))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "noiser", "noisy"].shape == (2, 3, 6)


def test_noiser_clear_errors():
    with pytest.raises(KeyError, match="latent"):
        FlowNoiser()(TensorDict({"x": torch.zeros(2)}, [2]))
    bad = _td()
    bad["observation", "latent"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        FlowNoiser()(bad)
    with pytest.raises(TypeError, match="floating"):
        FlowNoiser()(TensorDict({"observation": {"latent": torch.zeros(2, 3, dtype=torch.long)}}, [2]))
    with pytest.raises(ValueError, match="sigma"):
        FlowNoiser(sigma=1.5)
    with pytest.raises(ValueError, match="shift"):
        FlowNoiser(shift=-1)
