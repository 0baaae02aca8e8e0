"""Frames stored at the size they are trained at (issue 23, item 1)."""
from __future__ import annotations

import pytest
import torch

from data_helpers import make_episode, write_lerobot
from nowwam.data import DatasetMismatchError, load_datasets, load_lerobot
from nowwam.data.frame_size import resize_frames, stored_frame_size
from nowwam.envs.image import resize_uint8
from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

KEY_MAP = "physical-intelligence"


def _source(tmp_path, size=32):
    eps = [(make_episode(6, s, size=size), "pick") for s in range(2)]
    return write_lerobot(tmp_path / "src", eps), eps


def test_resize_frames_is_the_evaluation_resize():
    frames = torch.randint(0, 256, (4, 3, 256, 256), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    assert torch.equal(resize_frames(frames, 224), resize_uint8(frames, (224, 224)))
    assert torch.equal(resize_frames(frames, (64, 96)), resize_uint8(frames, (64, 96)))


def test_conversion_stores_frames_at_the_training_size(tmp_path):
    src, eps = _source(tmp_path)
    ds = load_datasets([src], tmp_path / "out", key_map=KEY_MAP, gripper=None, image_size=16, progress=False)
    assert ds.data[IMAGE_KEY].shape[-2:] == (16, 16) and ds.data[WRIST_IMAGE_KEY].shape[-2:] == (16, 16)
    assert ds.info["frame_size"] == [16, 16]
    # the pixels are those the evaluation resize gives the source frames (PNG is lossless)
    source = eps[0][0]["image"].permute(0, 3, 1, 2)
    assert torch.equal(ds.episode(0)[IMAGE_KEY].as_subclass(torch.Tensor), resize_uint8(source, (16, 16)))
    # numeric features untouched
    assert torch.equal(ds.episode(0)["action"].as_subclass(torch.Tensor), eps[0][0]["actions"])


def test_reuse_at_another_size_is_refused_by_name(tmp_path):
    src, _ = _source(tmp_path)
    load_datasets([src], tmp_path / "out", key_map=KEY_MAP, gripper=None, image_size=16, progress=False)
    again = load_datasets([src], tmp_path / "out", key_map=KEY_MAP, gripper=None, image_size=16, progress=False)
    assert again.info["frame_size"] == [16, 16]
    with pytest.raises(DatasetMismatchError, match=r"stored at 16x16, but this run asks for 24x24"):
        load_datasets([src], tmp_path / "out", key_map=KEY_MAP, gripper=None, image_size=24, progress=False)
    with pytest.raises(DatasetMismatchError, match=r"stored at 16x16, but this run asks for the source size"):
        load_datasets([src], tmp_path / "out", key_map=KEY_MAP, gripper=None, progress=False)
    ds = load_datasets([src], tmp_path / "out", key_map=KEY_MAP, gripper=None, image_size=24, overwrite=True, progress=False)
    assert ds.data[IMAGE_KEY].shape[-2:] == (24, 24)


def test_single_source_readers_take_the_size(tmp_path):
    src, _ = _source(tmp_path)
    ds = load_lerobot(src, tmp_path / "out", key_map={"image": IMAGE_KEY, "actions": "action"}, image_size=(8, 12),
                      progress=False)
    assert ds.data[IMAGE_KEY].shape[-2:] == (8, 12)


def test_sources_of_different_resolutions_meet_at_one_size(tmp_path):
    a = write_lerobot(tmp_path / "a", [(make_episode(4, 0, size=32), "pick")])
    b = write_lerobot(tmp_path / "b", [(make_episode(4, 1, size=24), "place")])
    ds = load_datasets([a, b], tmp_path / "out", key_map=KEY_MAP, gripper=None, image_size=16, progress=False)
    assert ds.data[IMAGE_KEY].shape == (8, 3, 16, 16)


def test_stored_frame_size_keeps_the_authors_margin_for_raw_augmentation():
    assert stored_frame_size(224, "none") == 224
    assert stored_frame_size(224, "online") == 256
    assert stored_frame_size(64, "cached") == 64  # the tutorial's frames are recorded at its size: no upsampling
