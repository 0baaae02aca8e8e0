"""Gripper convention: recorded per dataset, stored in the bundle, applied before env.step (trains nothing)."""
from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from data_helpers import make_episode, write_lerobot
from nowwam.data import load_datasets, load_lerobot
from nowwam.data.gripper import convert_gripper, gripper_to_env, infer_gripper_convention
from nowwam.eval import ConstantChunkPolicy, EvalTask
from nowwam.eval.policies import with_gripper_convention
from nowwam.eval.runner import EpisodeRunner
from nowwam.keys import ACTION_KEY
from nowwam.training.bundle import EncoderSpec, read_gripper_convention, write_policy_bundle
from nowwam.training.config import ExperimentConfig


class RecordingEnv(EnvBase):
    """Records every action ``env.step`` receives."""

    def __init__(self, steps: int = 20):
        super().__init__()
        self.observation_spec = Composite(observation=Composite(state=Unbounded(shape=(8,))))
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self.max_episode_steps, self.received, self._t = steps, [], 0

    def _reset(self, td=None, **kwargs):
        self._t = 0
        return TensorDict({"observation": {"state": torch.zeros(8)}}, []).update(self.full_done_spec.zero())

    def _step(self, td):
        self.received.append(td["action"].clone())
        self._t += 1
        done = torch.tensor([self._t >= self.max_episode_steps])
        return TensorDict({"observation": {"state": torch.zeros(8)}, "reward": torch.zeros(1),
                           "done": done, "terminated": torch.zeros(1, dtype=torch.bool), "truncated": done}, [])

    def _set_seed(self, seed):
        pass


class ChunkPolicy(ConstantChunkPolicy):
    """Emits a fixed ``[16, 7]`` chunk (gripper values in the dataset's convention)."""

    def __init__(self, chunk):
        super().__init__(chunk[0], chunk_size=chunk.shape[0])
        self.register_buffer("chunk", chunk)

    def forward(self, td):
        td.set(("vla_action", "chunk"), self.chunk.expand(*td.get(("observation", "state")).shape[:-1], *self.chunk.shape).clone())
        return td


# dataset-convention gripper predictions, and the command the simulator must get (-1 open, +1 close)
CASES = {
    "pm1": ([-0.9, -0.2, 0.0, 0.1, 0.7, 1.0], [-1, -1, -1, 1, 1, 1]),
    "unit": ([1.0, 0.8, 0.5, 0.45, 0.1, 0.0], [-1, -1, -1, 1, 1, 1]),
}


@pytest.mark.parametrize("convention", sorted(CASES))
def test_command_reaching_the_env_has_the_right_polarity_and_is_exactly_pm1(convention, tmp_path):
    values, want = CASES[convention]
    chunk = torch.zeros(16, 7)
    chunk[:, :6] = torch.linspace(-0.5, 0.5, 6)
    chunk[:, 6] = torch.tensor(values * 3)[:16]
    env = RecordingEnv(steps=12)
    # the bundle carries the convention; the eval path reads it back and wraps the policy
    write_policy_bundle(tmp_path, ExperimentConfig(), EncoderSpec(), gripper={"convention": convention, "index": 6})
    gripper = read_gripper_convention(tmp_path)
    policy = with_gripper_convention(ChunkPolicy(chunk), gripper["convention"], gripper["index"])
    record = EpisodeRunner(policy, env_fn=lambda task: env, chunk_size=16, execute=12).run(EvalTask("libero_goal", 0))
    assert record["error"] is None and record["steps"] == 12
    sent = torch.stack(env.received)
    assert sent[:, 6].tolist() == [float(x) for x in (want * 3)[:12]]
    assert torch.equal(sent[:, :6], chunk[:12, :6])  # the arm command is untouched
    # without the post-processing the env would get the raw (wrong-polarity for "unit") values
    env.received.clear()
    EpisodeRunner(ChunkPolicy(chunk), env_fn=lambda task: env, chunk_size=16, execute=12).run(EvalTask("libero_goal", 0))
    assert torch.stack(env.received)[:, 6].tolist() == chunk[:12, 6].tolist()


def test_bundle_without_convention_and_bad_convention(tmp_path):
    write_policy_bundle(tmp_path, ExperimentConfig(), EncoderSpec())
    assert read_gripper_convention(tmp_path) is None
    (tmp_path / "policy.json").write_text(json.dumps({"gripper": {"convention": "inverted", "index": 6}}))
    with pytest.raises(ValueError, match="unknown gripper convention 'inverted'"):
        read_gripper_convention(tmp_path)


def test_conversion_and_inference():
    u = torch.tensor([0.0, 0.25, 1.0])
    assert convert_gripper(u, "unit", "pm1").tolist() == [1.0, 0.5, -1.0]
    assert torch.equal(convert_gripper(convert_gripper(u, "unit", "pm1"), "pm1", "unit"), u)
    assert gripper_to_env(torch.tensor([0.0, 1.0]), "unit").tolist() == [1.0, -1.0]
    assert infer_gripper_convention(-1, 1) == "pm1" and infer_gripper_convention(0, 1) == "unit"
    assert infer_gripper_convention(-1, -1) == "pm1" and infer_gripper_convention(0, 0) == "unit"
    with pytest.raises(ValueError, match="reads the same in both conventions; declare it"):
        infer_gripper_convention(1, 1, where="ds")
    with pytest.raises(ValueError, match=r"ds: gripper action values span \[-3, 2\], outside \[-1, 1\]"):
        infer_gripper_convention(-3, 2, where="ds")


def _gripper_episode(length, seed, values):
    frames = make_episode(length, seed, size=8)
    frames["actions"][:, -1] = torch.tensor(values, dtype=torch.float32)
    return frames


def test_convention_recorded_per_dataset_and_mixed_sets(tmp_path):
    pm1 = write_lerobot(tmp_path / "pm1", [(_gripper_episode(4, 0, [-1, -1, 1, 1]), "a")])
    unit = write_lerobot(tmp_path / "unit", [(_gripper_episode(4, 1, [1, 1, 0, 0]), "b")])
    ds = load_lerobot(unit, tmp_path / "o1", gripper="auto", progress=False)
    assert ds.info["gripper"] == {"convention": "unit", "index": 6, "per_source": ["unit"]}
    assert json.loads((tmp_path / "o1" / "nowwam_dataset.json").read_text())["info"]["gripper"]["convention"] == "unit"
    with pytest.raises(ValueError, match="declared 'pm1' but its values span \\[0, 1\\], which reads as 'unit'"):
        load_lerobot(unit, tmp_path / "o1", gripper="pm1", progress=False)
    # inferred conventions that differ: a clear error asking to declare them
    with pytest.raises(ValueError, match=r"different conventions \(.*pm1: pm1, .*unit: unit\); declare"):
        load_datasets([pm1, unit], tmp_path / "o2", progress=False)
    # declared: the second source is mapped to the first's convention while converting
    ds = load_datasets([pm1, unit], tmp_path / "o3", gripper=["pm1", "unit"], progress=False)
    assert ds.info["gripper"]["convention"] == "pm1"
    assert ds.data[ACTION_KEY][:, -1].tolist() == [-1, -1, 1, 1, -1, -1, 1, 1]
    assert [s["gripper"] for s in ds.sources] == ["pm1", "unit"]
