"""Datasets as users have them on disk (issue 23, item 4): LeRobot names, SO-101 grippers."""
from __future__ import annotations

import logging

import pytest
import torch

from data_helpers import make_episode
from nowwam.data import LeRobotWriter, load_datasets, load_lerobot
from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY


def _so101(root, episodes=2, length=6):
    """A LeRobot-named set with a 6-dim action whose gripper dim holds degrees (0.16 .. 39.6), as SO-101 stores."""
    with LeRobotWriter(root, fps=30, camera_features=["observation.images.image", "observation.images.wrist_image"]) as w:
        for e in range(episodes):
            f = make_episode(length, e, size=8, action_dim=6)
            action = f["actions"]
            action[:, -1] = torch.linspace(0.16, 39.6, length)
            w.add_episode({"observation.images.image": f["image"], "observation.images.wrist_image": f["wrist_image"],
                           "observation.state": f["state"][:, :6], "action": action}, task="fold the cloth")
    return root


def test_auto_gripper_outside_both_conventions_records_none_with_a_warning(tmp_path, caplog):
    src = _so101(tmp_path / "so101")
    with caplog.at_level(logging.WARNING, logger="nowwam.data.convert"):
        ds = load_datasets([src], tmp_path / "out", gripper="auto", progress=False)
    assert ds.info["gripper"]["convention"] is None
    assert ds.info["gripper"]["per_source"] == ["none"]
    assert any("outside [-1, 1]" in r.getMessage() and "no gripper convention" in r.getMessage() for r in caplog.records)
    # a declared convention that the values contradict still fails loudly
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        load_datasets([src], tmp_path / "out2", gripper="pm1", progress=False)


def test_load_lerobot_defaults_to_the_layout_info_json_names(tmp_path):
    src = _so101(tmp_path / "so101")
    ds = load_lerobot(src, tmp_path / "out", progress=False)  # no key_map: LeRobot's own names, guessed
    keys = set(ds.data.keys(True, True))
    assert {IMAGE_KEY, WRIST_IMAGE_KEY, STATE_KEY, ACTION_KEY} <= keys
    assert ds.data[ACTION_KEY].shape[-1] == 6


def test_mixed_embodiments_pad_the_state_with_a_mask(tmp_path):
    from data_helpers import write_lerobot
    from nowwam.data import STATE_DIM_MASK_KEY

    six = make_episode(3, 0, size=8, action_dim=6)
    six["state"] = six["state"][:, :6]
    a = write_lerobot(tmp_path / "so101", [(six, "fold")])
    b = write_lerobot(tmp_path / "libero", [(make_episode(4, 1, size=8), "pick")])
    ds = load_datasets([a, b], tmp_path / "out", gripper=None, pad_action_dim=7, pad_state_dim=8, progress=False)
    state, mask = ds.data[STATE_KEY], ds.data[STATE_DIM_MASK_KEY]
    assert state.shape == (7, 8) and mask.dtype == torch.bool
    assert mask[:3].tolist() == [[True] * 6 + [False] * 2] * 3 and bool(mask[3:].all())
    assert torch.equal(state[:3, :6], six["state"]) and bool((state[:3, 6:] == 0).all())
    assert ds.data["action_dim_is_valid"][:3, 6].tolist() == [False] * 3
    with pytest.raises(ValueError, match=r"pad_state_dim=4 is smaller than the state dim 6"):
        load_datasets([a], tmp_path / "out2", gripper=None, pad_state_dim=4, progress=False)
