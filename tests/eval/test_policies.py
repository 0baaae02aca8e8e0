"""The gripper wrapper moved down beside GripperToEnv; evaluation keeps its name."""
from __future__ import annotations

import torch
from tensordict import TensorDict

from nowwam.data import gripper
from nowwam.eval import policies
from nowwam.eval.policies import ConstantChunkPolicy, with_gripper_convention


def test_with_gripper_convention_is_the_data_layers_one():
    assert policies.with_gripper_convention is gripper.with_gripper_convention


def test_with_gripper_convention_maps_a_chunk_policy_to_the_simulators_pm1():
    chunk = torch.zeros(7)
    chunk[-1] = 0.1  # "closed" in the [0, 1] convention
    td = TensorDict({"observation": {"state": torch.zeros(1, 8)}}, [1])
    out = with_gripper_convention(ConstantChunkPolicy(chunk, chunk_size=3), "unit")(td)["vla_action", "chunk"]
    assert out[0, :, -1].tolist() == [1.0, 1.0, 1.0] and with_gripper_convention(ConstantChunkPolicy(), None)
