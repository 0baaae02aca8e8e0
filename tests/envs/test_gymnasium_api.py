"""gymnasium's API over the LIBERO / LIBERO-Plus envs: registration, check_env, seeded resets (issue 24.6)."""
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from nowwam.envs.gymnasium_api import GymnasiumEnv, register_envs

SMALL = dict(image_size=32, render_size=32, settle_steps=1)


def test_the_ids_are_registered_with_their_factories():
    for env_id in register_envs():
        spec = gymnasium.spec(env_id)
        assert spec.entry_point.startswith("nowwam.envs.gymnasium_api:make_")


def test_a_batched_env_is_refused_by_name():
    from torchrl.envs import SerialEnv

    from tests.eval.fake_env import FakeLiberoEnv

    with pytest.raises(ValueError, match="unbatched env"):
        GymnasiumEnv(SerialEnv(2, FakeLiberoEnv))


@pytest.mark.slow
def test_libero_passes_check_env_and_a_seeded_reset_repeats():
    env = gymnasium.make("nowwam/LIBERO-v0", suite="libero_object", task_id=0, max_steps=5, **SMALL)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        first, _ = env.reset(seed=3, options={"init_state_id": 4})
        assert env.observation_space.contains(first)
        assert first["image"].shape == (32, 32, 3) and first["instruction"].startswith("pick up the alphabet soup")
        again, _ = env.reset(seed=3, options={"init_state_id": 4})
        other, _ = env.reset(seed=3, options={"init_state_id": 5})
        np.testing.assert_array_equal(first["state"], again["state"])
        assert not np.array_equal(first["image"], other["image"])  # another stored init state: objects elsewhere
        truncated = False
        for _ in range(5):
            _, _, terminated, truncated, info = env.step(np.zeros(7, np.float32))
            assert not terminated and info == {"success": False}
        assert truncated  # max_steps=5
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros(6, np.float32))
        with pytest.raises(ValueError, match="unknown reset options"):
            env.reset(options={"init_state": 1})
    finally:
        env.close()


@pytest.mark.slow
def test_a_liberoplus_task_passes_check_env():
    pytest.importorskip("liberoplus")
    from nowwam.envs.liberoplus import liberoplus_protocol

    task = next(t for t in liberoplus_protocol(["libero_spatial"], ["camera"]))
    env = gymnasium.make("nowwam/LIBERO-Plus-v0", suite=task.suite, task=task, max_steps=5, **SMALL)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
    finally:
        env.close()

