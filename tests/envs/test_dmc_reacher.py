"""dm_control reacher env builder and its privileged-state expert."""
import importlib.util

import pytest
import torch
from tensordict import TensorDict

from nowwam.envs.dmc_reacher import REACHER_LINKS, ReacherExpert, make_reacher_env

HAS_DMC = importlib.util.find_spec("dm_control") is not None
needs_dmc = pytest.mark.skipif(not HAS_DMC, reason="needs dm_control (the [libero] extra; CI installs it)")


def fingertip(q: torch.Tensor) -> torch.Tensor:
    l1, l2 = REACHER_LINKS
    return torch.stack([l1 * q[..., 0].cos() + l2 * (q[..., 0] + q[..., 1]).cos(),
                        l1 * q[..., 0].sin() + l2 * (q[..., 0] + q[..., 1]).sin()], -1)


def test_expert_step_moves_the_fingertip_towards_the_target():
    torch.manual_seed(0)
    wrist = (torch.rand(64) * 2 + 0.5) * torch.where(torch.rand(64) < 0.5, -1.0, 1.0)  # bent, not stretched out
    q = torch.stack([torch.rand(64) * 6 - 3, wrist], -1)
    offset = torch.randn(64, 2) * 0.01
    # small offsets and no damping: no clipping, the action is the exact inverse-kinematics step
    expert = ReacherExpert(kp=1.0, kd=0.0, damping=1e-9)
    step = expert.act(q, torch.zeros(64, 2), offset)
    moved = fingertip(q + 1e-3 * step) - fingertip(q)
    cosine = torch.nn.functional.cosine_similarity(moved, offset, dim=-1)
    assert (cosine > 0.99).all(), cosine.min()


def test_expert_clips_damps_and_names_missing_keys():
    expert = ReacherExpert()
    td = TensorDict({"position": torch.zeros(3, 2), "velocity": torch.tensor([[0.0, 0.0], [50.0, 0.0], [-50.0, 0.0]]),
                     "to_target": torch.zeros(3, 2)}, [3])
    action = expert(td)["action"]
    assert action.abs().max() <= 1.0 and action[1, 0] == -1.0 and action[2, 0] == 1.0
    with pytest.raises(KeyError, match="to_target"):
        expert(TensorDict({"position": torch.zeros(2), "velocity": torch.zeros(2)}, []))
    with pytest.raises(ValueError, match="kp"):
        ReacherExpert(kp=0.0)


@pytest.mark.parametrize("kwargs", [{"image_size": 8}, {"image_size": 31.5}, {"time_limit": 0.0}])
def test_bad_env_arguments_are_named(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        make_reacher_env(**kwargs)


@needs_dmc
@pytest.mark.slow
def test_expert_solves_reacher_from_the_torchrl_env_and_frames_match_dm_control():
    env = make_reacher_env(seed=0, image_size=32, time_limit=1.2)
    td = env.reset()
    # the long-lived camera renders exactly what dm_control's own render gives
    reference = env.base_env._env.physics.render(height=32, width=32, camera_id=0)
    assert torch.equal(td["pixels"], torch.as_tensor(reference.copy()))
    assert td["observation", "state"].dtype == torch.float32
    reached = []
    for seed in range(5):
        env.set_seed(100 + seed)
        rollout = env.rollout(1000, ReacherExpert())
        assert rollout.shape[0] == 60  # 1.2 s at 50 control steps per second
        reached.append(bool((rollout["next", "reward"] > 0).any()))
    assert all(reached), reached
    # same seed, same episode
    env.set_seed(7)
    first = env.rollout(5, ReacherExpert())["pixels"]
    env.set_seed(7)
    assert torch.equal(first, env.rollout(5, ReacherExpert())["pixels"])
