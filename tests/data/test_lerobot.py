"""LeRobot v2.x layout: write with LeRobotWriter, read back with load_lerobot."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from data_helpers import make_episode, write_lerobot
from nowwam.data import (
    LIBERO_LEROBOT_KEY_MAP,
    DatasetMismatchError,
    LeRobotFormatError,
    LeRobotWriter,
    load_lerobot,
)
from nowwam.data import lerobot as lerobot_mod
from nowwam.data.video import encode_video
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_DIM_MASK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY


def _check_exact(ds, episodes):
    assert len(ds) == sum(len(f["actions"]) for f, _ in episodes)
    assert ds.tasks == ["pick up the bowl", "put the cup on the plate"]
    for i, (frames, task) in enumerate(episodes):
        ep = ds.episode(i)
        assert torch.equal(ep[IMAGE_KEY], frames["image"].permute(0, 3, 1, 2))
        assert torch.equal(ep[WRIST_IMAGE_KEY], frames["wrist_image"].permute(0, 3, 1, 2))
        assert torch.equal(ep[STATE_KEY], frames["state"])
        assert torch.equal(ep[ACTION_KEY], frames["actions"])
        assert ds.tasks[int(ep["task_index"][0])] == task
        assert ep["frame"].tolist() == list(range(len(frames["actions"])))
        assert ep["next", "done"].squeeze(-1).tolist() == [False] * (len(frames["actions"]) - 1) + [True]


def test_layout_matches_lerobot_v2(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.0" and info["total_episodes"] == 4 and info["total_frames"] == 43
    assert info["features"]["image"] == {"dtype": "image", "shape": [16, 16, 3], "names": ["height", "width", "channel"]}
    assert info["features"]["actions"]["shape"] == [7]
    table = pq.read_table(root / "data" / "chunk-000" / "episode_000001.parquet")
    assert table.column_names[:4] == ["image", "wrist_image", "state", "actions"]
    assert table.schema.field("image").type.names == ["bytes", "path"]
    assert table.column("index").to_pylist() == list(range(20, 25))
    assert [json.loads(x) for x in (root / "meta" / "tasks.jsonl").read_text().splitlines()] == [
        {"task_index": 0, "task": "pick up the bowl"}, {"task_index": 1, "task": "put the cup on the plate"}]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    all_actions = torch.cat([f["actions"] for f, _ in episodes])
    np.testing.assert_allclose(stats["actions"]["max"], all_actions.max(0).values.numpy(), rtol=1e-6)
    assert np.asarray(stats["image"]["mean"]).shape == (3, 1, 1)


def test_image_parquet_roundtrip_exact(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes)
    ds = load_lerobot(root, tmp_path / "out", progress=False)
    _check_exact(ds, episodes)
    assert ds.data[ACTION_DIM_MASK_KEY].all()
    # recorded statistics are those of the data
    assert ds.stats["action"]["min"] == pytest.approx(ds.data[ACTION_KEY].min(0).values.tolist(), abs=1e-6)


def test_video_roundtrip_lossless(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes, video=True, video_codec="libx264rgb")
    assert (root / "videos" / "chunk-000" / "image" / "episode_000002.mp4").is_file()
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["wrist_image"]["dtype"] == "video"
    ds = load_lerobot(root, tmp_path / "out", progress=False)
    _check_exact(ds, episodes)


def test_video_roundtrip_lossy_within_tolerance(tmp_path):
    eps = [(make_episode(12, 0, size=32, smooth=True), "pick up the bowl"), (make_episode(3, 1, size=32, smooth=True), "put the cup on the plate")]
    root = write_lerobot(tmp_path / "src", eps, video=True, video_codec="libx264")
    ds = load_lerobot(root, tmp_path / "out", progress=False)
    for i, (frames, _) in enumerate(eps):
        got = ds.episode(i)[IMAGE_KEY].float()
        want = frames["image"].permute(0, 3, 1, 2).float()
        assert got.shape == want.shape
        assert (got - want).abs().mean() < 4.0  # CRF 18 yuv420p on smooth content
        assert torch.equal(ds.episode(i)[ACTION_KEY], frames["actions"])  # numeric data stays exact


def test_chunks_pad_at_episode_ends(tmp_path, episodes):
    ds = load_lerobot(write_lerobot(tmp_path / "src", episodes), tmp_path / "out", progress=False, chunk_size=16)
    short = ds.episode(1)  # 5 steps < 16
    assert short[ACTION_CHUNK_KEY].shape == (5, 16, 7)
    assert short[ACTION_IS_PAD_KEY][0].tolist() == [False] * 5 + [True] * 11
    assert short[ACTION_IS_PAD_KEY][4].tolist() == [False] + [True] * 15
    assert torch.equal(short[ACTION_CHUNK_KEY][2, :3], episodes[1][0]["actions"][2:5])
    assert torch.equal(short[ACTION_CHUNK_KEY][2, 3:], episodes[1][0]["actions"][4].expand(13, 7))  # repeat last
    single = ds.episode(2)
    assert single[ACTION_IS_PAD_KEY].tolist() == [[False] + [True] * 15]
    long = ds.episode(0)  # chunks never leak into the next episode
    assert not long[ACTION_IS_PAD_KEY][4].any() and long[ACTION_IS_PAD_KEY][5, -1]
    assert torch.equal(long[ACTION_CHUNK_KEY][19, 1], episodes[0][0]["actions"][19])


def test_zero_pad_and_action_dim_padding(tmp_path, episodes):
    ds = load_lerobot(write_lerobot(tmp_path / "src", episodes), tmp_path / "out", progress=False, pad="zero", pad_action_dim=10)
    ep = ds.episode(1)
    assert ep[ACTION_KEY].shape == (5, 10) and (ep[ACTION_KEY][:, 7:] == 0).all()
    assert ep[ACTION_DIM_MASK_KEY][0].tolist() == [True] * 7 + [False] * 3
    assert (ep[ACTION_CHUNK_KEY][0, 5:] == 0).all()


def test_replay_buffer_samples_and_slices(tmp_path, episodes):
    ds = load_lerobot(write_lerobot(tmp_path / "src", episodes), tmp_path / "out", progress=False)
    from tensordict import MemoryMappedTensor

    assert all(isinstance(v, MemoryMappedTensor) for v in ds.data.values(True, True))
    rb = ds.replay_buffer(batch_size=6)
    batch = rb.sample()
    assert batch[IMAGE_KEY].shape == (6, 3, 16, 16) and batch[ACTION_CHUNK_KEY].shape == (6, 16, 7)
    assert [ds.tasks[i] for i in batch["task_index"].tolist()] == list(batch["language_instruction"])
    rb = ds.replay_buffer(batch_size=8, slice_len=4, strict_length=True)
    s = rb.sample().reshape(2, 4)
    for row in s.unbind(0):
        assert (row["episode"] == row["episode"][0]).all()
        assert (row["frame"].diff() == 1).all()
    # keys=... leaves the images out of storage
    rb = ds.replay_buffer(batch_size=2, keys=[ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, STATE_KEY])
    assert IMAGE_KEY not in rb.sample().keys(True)


def test_conversion_is_reused_and_mismatch_refused(tmp_path, episodes, monkeypatch):
    root = write_lerobot(tmp_path / "src", episodes)
    load_lerobot(root, tmp_path / "out", progress=False)

    def _fail(*a, **k):
        raise AssertionError("source read again")

    monkeypatch.setattr(lerobot_mod, "read_lerobot_episode", _fail)
    again = load_lerobot(root, tmp_path / "out", progress=False)
    assert len(again) == 43
    with pytest.raises(DatasetMismatchError, match="fingerprint"):
        load_lerobot(root, tmp_path / "out", progress=False, chunk_size=8)
    monkeypatch.undo()
    ds = load_lerobot(root, tmp_path / "out", progress=False, chunk_size=8, overwrite=True)
    assert ds.data[ACTION_CHUNK_KEY].shape[1] == 8


def test_custom_key_map_and_subset(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes)
    ds = load_lerobot(root, tmp_path / "out", key_map={"wrist_image": ("observation", "cam"), "actions": ACTION_KEY},
                      episodes=[3, 0], progress=False)
    assert set(ds.data.keys(True, True)) >= {("observation", "cam"), ACTION_KEY}
    assert IMAGE_KEY not in ds.data.keys(True, True)
    assert torch.equal(ds.episode(0)[ACTION_KEY], episodes[3][0]["actions"])


def test_writer_frame_api_append_and_discard(tmp_path):
    root = tmp_path / "src"
    with LeRobotWriter(root, fps=10, camera_features=["image"]) as w:
        for t in range(3):
            w.add_frame({"image": torch.zeros(3, 8, 8, dtype=torch.uint8), "actions": torch.full((2,), float(t))})
        w.save_episode("a")
        w.add_frame({"image": torch.zeros(3, 8, 8, dtype=torch.uint8), "actions": torch.zeros(2)})
        w.clear_episode()  # a failed scripted rollout
    with pytest.raises(FileExistsError):
        LeRobotWriter(root, fps=10, camera_features=["image"])
    with LeRobotWriter(root, fps=10, camera_features=["image"], mode="append") as w:
        w.add_episode({"image": torch.ones(2, 8, 8, 3, dtype=torch.uint8), "actions": torch.full((2, 2), 5.0)}, "b")
    ds = load_lerobot(root, tmp_path / "out", key_map={"image": IMAGE_KEY, "actions": ACTION_KEY}, progress=False)
    assert len(ds) == 5 and ds.tasks == ["a", "b"]
    assert ds.stats["action"]["max"] == [5.0, 5.0]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats["actions"]["max"] == [5.0, 5.0] and stats["actions"]["count"] == [5]
    assert stats["actions"]["mean"] == pytest.approx([(0 + 1 + 2 + 10) / 5] * 2)


def test_writer_rejects_bad_input(tmp_path):
    w = LeRobotWriter(tmp_path / "w", fps=10, camera_features=["image"])
    with pytest.raises(ValueError, match="camera 'image'"):
        w.add_frame({"image": torch.zeros(8, 8, 3), "actions": torch.zeros(2)})  # float image
    with pytest.raises(ValueError, match="NaN"):
        w.add_frame({"image": torch.zeros(8, 8, 3, dtype=torch.uint8), "actions": torch.tensor([float("nan"), 0.0])})
    with pytest.raises(ValueError, match="no frames"):
        w.save_episode("x")


def test_corrupted_parquet_named(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes)
    bad = root / "data" / "chunk-000" / "episode_000002.parquet"
    bad.write_bytes(b"not a parquet file")
    with pytest.raises(LeRobotFormatError, match="episode_000002.parquet"):
        load_lerobot(root, tmp_path / "out", progress=False)


def test_missing_and_mismatched_files_named(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes, video=True)
    (root / "videos" / "chunk-000" / "wrist_image" / "episode_000001.mp4").unlink()
    with pytest.raises(FileNotFoundError, match="wrist_image/episode_000001.mp4"):
        load_lerobot(root, tmp_path / "out", progress=False)
    # a video shorter than its episode
    frames = episodes[1][0]["wrist_image"][:2].numpy()
    encode_video(frames, root / "videos" / "chunk-000" / "wrist_image" / "episode_000001.mp4", fps=10)
    with pytest.raises(LeRobotFormatError, match="episode_000001.mp4 has no frame at .* it has 2 frames"):
        load_lerobot(root, tmp_path / "out", progress=False)


def test_meta_errors_named(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes)
    with pytest.raises(KeyError, match="'cam'"):
        load_lerobot(root, tmp_path / "out", key_map={"cam": IMAGE_KEY, "actions": ACTION_KEY}, progress=False)
    with pytest.raises(ValueError, match="must send a feature to 'action'"):
        load_lerobot(root, tmp_path / "out", key_map={"state": STATE_KEY}, progress=False)
    # episodes.jsonl disagrees with the parquet
    lines = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    row = json.loads(lines[0]); row["length"] = 21; lines[0] = json.dumps(row)
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(LeRobotFormatError, match=r"episode_000000.parquet\) has 20 rows but meta/ says episode 0 has length 21"):
        load_lerobot(root, tmp_path / "out", progress=False)
    (root / "meta" / "info.json").write_text("{broken")
    with pytest.raises(LeRobotFormatError, match="info.json"):
        load_lerobot(root, tmp_path / "out", progress=False)


def test_default_key_map_is_libero():
    assert LIBERO_LEROBOT_KEY_MAP == {"image": IMAGE_KEY, "wrist_image": WRIST_IMAGE_KEY, "state": STATE_KEY, "actions": ACTION_KEY}


def test_damaged_conversion_refused(tmp_path, episodes):
    from nowwam.data import FrameDataset

    ds = load_lerobot(write_lerobot(tmp_path / "src", episodes), tmp_path / "out", progress=False)
    target = ds.path / "frames" / "action.memmap"
    del ds
    target.write_bytes(target.read_bytes()[:-4])
    with pytest.raises(DatasetMismatchError, match="action.memmap has .* bytes, expected"):
        FrameDataset(tmp_path / "out")


def test_conversion_by_an_older_format_is_replaced(tmp_path, episodes):
    root = write_lerobot(tmp_path / "src", episodes)
    load_lerobot(root, tmp_path / "out", progress=False)
    sidecar = tmp_path / "out" / "nowwam_dataset.json"
    meta = json.loads(sidecar.read_text())
    meta["format_version"] = 1
    sidecar.write_text(json.dumps(meta))
    ds = load_lerobot(root, tmp_path / "out", progress=False)  # re-converted, no mismatch error
    assert ds.meta["format_version"] == 2 and ds.data["source_episode"].tolist()[-17:] == [3] * 17
