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
