"""The LIBERO (regression) head's noise: fresh per call by default, a deterministic mode on request (issue 12)."""
import pytest
import torch
from tensordict import TensorDict

from nowwam.modules import NowWAM
from nowwam.modules.policy import NowWAMActor, make_nowwam_policy, set_noise_seed


def _obs(batch=2) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict({"observation": {
        "latent": torch.randn(batch, 128, 2, 4, generator=g), "state": torch.randn(batch, 8, generator=g),
        "text_embeds": torch.randn(batch, 5, 48, generator=g), "text_mask": torch.ones(batch, 5, dtype=torch.bool)}},
        [batch])


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return NowWAM.tiny(head="regression").eval()


def test_by_default_one_observation_gives_different_chunks_call_to_call(model):
    actor = NowWAMActor(model, generator=torch.Generator().manual_seed(0))  # as a policy folder builds it
    a, b = actor(_obs())["vla_action", "chunk"], actor(_obs())["vla_action", "chunk"]
    assert not torch.allclose(a, b)  # what the docstring now says


def test_noise_seed_gives_the_same_chunk_every_call_whatever_ran_before(model):
    actor = NowWAMActor(model, generator=torch.Generator().manual_seed(0), noise_seed=3)
    first = actor(_obs())["vla_action", "chunk"]
    actor(_obs(batch=5))  # another call in between draws noise too
    torch.manual_seed(123)
    assert torch.equal(first, actor(_obs())["vla_action", "chunk"])
    unseeded = NowWAMActor(model, noise_seed=3)  # no generator of its own: one is made per call
    assert torch.equal(first, unseeded(_obs())["vla_action", "chunk"])


def test_set_noise_seed_switches_a_whole_policy_and_back(model):
    policy = make_nowwam_policy(NowWAMActor(model, generator=torch.Generator().manual_seed(0)))
    assert set_noise_seed(policy, 0) == 1
    assert torch.equal(policy(_obs())["action"], policy(_obs())["action"])
    set_noise_seed(policy, None)
    assert not torch.equal(policy(_obs())["action"], policy(_obs())["action"])
    with pytest.raises(ValueError, match="no NowWAMActor"):
        set_noise_seed(torch.nn.Linear(2, 2), 0)


def test_a_bad_seed_and_compile_are_refused_by_name(model):
    with pytest.raises(TypeError, match="noise_seed must be an int"):  # when set, before any call
        NowWAMActor(model, noise_seed="0")
    with pytest.raises(ValueError, match="noise_seed"):
        NowWAMActor(model, noise_seed=0).compile()
    compiled = NowWAMActor(model).compile()
    with pytest.raises(ValueError, match="noise_seed cannot be used on a compiled actor"):
        compiled.noise_seed = 0
