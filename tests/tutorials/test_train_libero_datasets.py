"""train_libero.py trains on several datasets at once from the command line (no simulator)."""
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from data_helpers import make_demo, make_episode, write_lerobot, write_libero_hdf5  # noqa: E402
from lerobot_v3_writer import write_lerobot_v3  # noqa: E402
from test_tutorials import run  # noqa: E402

LEROBOT_NAMES = {"image": "observation.images.image", "wrist_image": "observation.images.wrist_image",
                 "state": "observation.state", "actions": "action"}


def _episode(length, seed, gripper):
    frames = make_episode(length, seed, size=64)
    frames["actions"][:, -1] = torch.tensor(gripper, dtype=torch.float32)
    return frames


def test_several_datasets_lerobot_v2_v3_and_hdf5(tmp_path):
    unit = write_lerobot(tmp_path / "goal_unit", [(_episode(6, 0, [1, 1, 0, 0, 0, 1]), "open the drawer")])
    v3 = write_lerobot_v3(tmp_path / "ten_v3", [(_episode(5, 1, [-1, 1, 1, -1, -1]), "stack the blocks")], names=LEROBOT_NAMES,
                          video=True)
    (tmp_path / "hdf5").mkdir()
    demo = make_demo(5, 2, size=64)
    demo["actions"][:, -1] = np.array([-1, 1, 1, 1, -1])
    write_libero_hdf5(tmp_path / "hdf5" / "put_cup_demo.hdf5", "put the cup on the plate", [demo])
    out = run("train_libero.py", "--dataset", str(unit), str(v3), "--hdf5", str(tmp_path / "hdf5"),
              "--features", "physical-intelligence", "lerobot", "libero-hdf5",
              "--gripper", "unit", "pm1", "pm1", "--eval-episodes", "0", "--cache", str(tmp_path / "cache"),
              "--out", str(tmp_path / "out"), "train.steps=2", "train.ckpt_every=2")
    assert "[data] 16 frames from 3 dataset(s), 3 task(s): ['open the drawer', 'stack the blocks', " \
           "'put the cup on the plate']; gripper unit" in out
    # the bundle carries the (first dataset's) convention the other two were mapped to
    assert json.loads((tmp_path / "out" / "policy.json").read_text())["gripper"] == {"convention": "unit", "index": 6}
    assert list((tmp_path / "out" / "checkpoints").glob("*.pt"))
    # the evaluation policy rebuilt from the run folder ends with the gripper post-processing: exactly -1 / +1
    from tensordict import NonTensorStack, TensorDict

    from nowwam.data.gripper import GripperToEnv
    from nowwam.training.bundle import load_policy_bundle

    policy, info = load_policy_bundle(tmp_path / "out")
    assert info["gripper"] == {"convention": "unit", "index": 6}
    assert isinstance(policy[-1], GripperToEnv) and policy[-1].convention == "unit"
    obs = TensorDict({"observation": {"image": torch.zeros(1, 3, 64, 64, dtype=torch.uint8),
                                      "wrist_image": torch.zeros(1, 3, 64, 64, dtype=torch.uint8),
                                      "state": torch.zeros(1, 8)},
                      "language_instruction": NonTensorStack.from_list(["stack the blocks"])}, [1])
    with torch.no_grad():
        chunk = policy(obs)["vla_action", "chunk"]
    assert chunk[..., 6].abs().eq(1).all()
