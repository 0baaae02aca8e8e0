"""Decode-on-read serves exactly the memmap conversion's pixels (issue 23, item 2)."""
from __future__ import annotations

import pytest
import torch

from data_helpers import make_episode
from lerobot_v3_writer import write_lerobot_v3
from nowwam.data import LeRobotWriter, load_lerobot
from nowwam.data.decode_on_read import load_lerobot_decode_on_read
from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

NAMES = {"image": "observation.images.image", "wrist_image": "observation.images.wrist_image",
         "state": "observation.state", "actions": "action"}


def _v2(root, codec="libx264rgb", size=16):
    with LeRobotWriter(root, fps=10, camera_features=[NAMES["image"], NAMES["wrist_image"]], video=True,
                       video_codec=codec) as w:
        for e in range(3):
            f = make_episode(5 + 2 * e, e, size=size, smooth=True)
            w.add_episode({NAMES[k]: v for k, v in f.items()}, task=f"task {e % 2}")
    return root


@pytest.mark.parametrize("codec", ["libx264rgb", "libx264"])
def test_decode_on_read_equals_the_memmap_conversion(tmp_path, codec):
    src = _v2(tmp_path / "src", codec)
    memmap = load_lerobot(src, tmp_path / "mm", gripper=None, progress=False)
    rows = load_lerobot_decode_on_read(src, tmp_path / "dor", gripper=None, progress=False, cache_frames=4)
    assert IMAGE_KEY not in rows.dataset.data.keys(True, True)  # the conversion holds no frames
    assert len(rows) == len(memmap)
    for i in [0, 4, 5, 12, 20, 3, 2, 1]:  # forwards, across episodes, then backwards (seeks)
        row = rows[i]
        for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
            assert torch.equal(row[key], memmap.data[key][i].as_subclass(torch.Tensor)), (i, key)
        assert torch.equal(row["action"], memmap.data["action"][i].as_subclass(torch.Tensor))


def test_decode_on_read_resizes_like_the_resized_conversion_and_in_workers(tmp_path):
    src = _v2(tmp_path / "src")
    resized = load_lerobot(src, tmp_path / "mm", gripper=None, image_size=8, progress=False)
    rows = load_lerobot_decode_on_read(src, tmp_path / "dor", gripper=None, image_size=8, progress=False)
    batches = list(rows.loader(batch_size=7, num_workers=2, shuffle=False))
    got = torch.cat([b[IMAGE_KEY] for b in batches])
    assert got.shape == (len(resized), 3, 8, 8)
    assert torch.equal(got, resized.data[IMAGE_KEY].as_subclass(torch.Tensor))


def test_decode_on_read_v3_several_episodes_per_mp4(tmp_path):
    eps = [(make_episode(4 + e, e, size=16, smooth=True), "a") for e in range(4)]
    src = write_lerobot_v3(tmp_path / "v3", eps, video=True, names=NAMES)
    memmap = load_lerobot(src, tmp_path / "mm", gripper=None, progress=False)
    rows = load_lerobot_decode_on_read(src, tmp_path / "dor", gripper=None, progress=False)
    for i in range(len(memmap)):
        assert torch.equal(rows[i][WRIST_IMAGE_KEY], memmap.data[WRIST_IMAGE_KEY][i].as_subclass(torch.Tensor)), i


def test_decode_on_read_needs_video_features(tmp_path):
    from data_helpers import write_lerobot

    src = write_lerobot(tmp_path / "png", [(make_episode(3, 0, size=8), "a")])
    with pytest.raises(ValueError, match="has no video features"):
        load_lerobot_decode_on_read(src, tmp_path / "o", gripper=None, progress=False)


@pytest.mark.parametrize("escape", ["absolute", "dotdot"])
def test_a_video_path_outside_the_dataset_is_refused(tmp_path, escape):
    # issue "policies and runs as users keep and share them", item 6: info.json's video_path pointing at
    # another dataset served its frames; the converting reader refuses it, and so must decode-on-read
    import json

    from nowwam.data import LeRobotFormatError

    src, other = _v2(tmp_path / "src"), _v2(tmp_path / "other")
    info = json.loads((src / "meta" / "info.json").read_text())
    template = info["video_path"]
    info["video_path"] = str(other.resolve() / template) if escape == "absolute" else f"../other/{template}"
    (src / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="not under the dataset root"):  # the converting reader
        load_lerobot(src, tmp_path / "mm", gripper=None, progress=False)
    with pytest.raises(LeRobotFormatError, match=r"not under the dataset .*video_path"):
        load_lerobot_decode_on_read(src, tmp_path / "dor", gripper=None, progress=False)
