"""A saved policy folder is readable by a colleague: its files get the mode open() gives under the umask.

Issue "policies and runs as users keep and share them", item 4 (atomic writes made every file 0600).
"""
import os

import pytest
import torch

from nowwam.data import BoundsNormalize
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
from nowwam.modules.model import NowWAM
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy

SPEC = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
CONFIG = {"model": {"chunk_size": 4}, "data": {"normalizer": "minmax"}}


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_a_saved_policy_folder_gets_the_modes_of_open_and_mkdir(tmp_path, mask):
    torch.manual_seed(0)
    model = NowWAM.from_config(CONFIG["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), 2 * torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    policy = NowWAMPolicy.from_parts(model, CONFIG, SPEC, norm, gripper="pm1")
    old = os.umask(mask)
    try:
        policy.save_pretrained(tmp_path / "policy")
    finally:
        os.umask(old)
    folder = tmp_path / "policy"
    files = {p.name: os.stat(p).st_mode & 0o777 for p in folder.rglob("*") if p.is_file()}
    assert {"model.safetensors", "config.json", "normalizer.json", "README.md"} <= set(files)
    assert set(files.values()) == {0o666 & ~mask}, files
    assert os.stat(folder).st_mode & 0o777 == 0o777 & ~mask
