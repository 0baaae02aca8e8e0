"""A LIBERO evaluation refuses a policy that records no gripper convention (issue 23, item 4)."""
import sys
from pathlib import Path

import pytest

from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import fake_env_fn  # noqa: E402


def _policy(gripper):
    policy = ConstantChunkPolicy()
    policy.recipe = {"data.image_size": 64, "data.gripper": gripper}  # as NowWAMPolicy's loaders set it
    return policy


def test_policy_without_gripper_convention_refused_on_libero(tmp_path):
    tasks = [EvalTask("libero_goal", 0, name="t0", seed=0, options={"max_episode_steps": 3})]
    with pytest.raises(ValueError, match=r"records no gripper convention.*libero simulator"):
        evaluate(tasks, tmp_path / "r.jsonl", policy=_policy(None), env_fn=fake_env_fn, progress=False)
    # a declared convention runs; so does a policy that is not from a policy folder
    assert len(evaluate(tasks, tmp_path / "a.jsonl", policy=_policy("pm1"), env_fn=fake_env_fn, progress=False)) == 1
    assert len(evaluate(tasks, tmp_path / "b.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False)) == 1
    # another benchmark (no LIBERO gripper) is not refused
    other = [EvalTask("gr1", 0, benchmark="robocasa", name="t0", seed=0, options={"max_episode_steps": 3})]
    assert len(evaluate(other, tmp_path / "c.jsonl", policy=_policy(None), env_fn=fake_env_fn, progress=False)) == 1
