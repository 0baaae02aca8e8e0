"""Writers of nowwam.data never write through a link planted in a folder someone sent (issue 21.2).

Every test plants a symlink to a "victim" file outside the folder, at the name
the writer used to write through (a fixed ``*.tmp`` name, or the target
itself), runs the writer, and checks the victim is untouched.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from data_helpers import make_episode
from nowwam.data import CacheMismatchError, LeRobotWriter, build_cache, build_frame_dataset, load_lerobot
from nowwam.safe_write import UnsafePathError

VICTIM_TEXT = "precious\n"


@pytest.fixture
def victim(tmp_path) -> Path:
    path = tmp_path / "elsewhere" / "victim.txt"
    path.parent.mkdir()
    path.write_text(VICTIM_TEXT)
    return path


def _plant(link: Path, target: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(target)


def _episode():
    return {"action": torch.randn(5, 2), ("observation", "state"): torch.randn(5, 3)}


def _convert(out: Path):
    return build_frame_dataset([(_episode(), 0)], total_frames=5, out_dir=out, tasks=["pick"], fingerprint="x",
                               chunk_size=4)


def test_the_dataset_sidecar_is_not_written_through_its_old_temp_name(tmp_path, victim):
    out = tmp_path / "out"
    _plant(out / "nowwam_dataset.json.tmp", victim)
    ds = _convert(out)
    assert victim.read_text() == VICTIM_TEXT
    assert json.loads((out / "nowwam_dataset.json").read_text())["num_frames"] == 5 and len(ds) == 5


def test_update_meta_is_not_written_through_a_planted_link(tmp_path, victim):
    ds = _convert(tmp_path / "out")
    _plant(ds.path / "nowwam_dataset.json.tmp", victim)
    ds.update_meta(info={"gripper": None})
    assert victim.read_text() == VICTIM_TEXT
    assert json.loads((ds.path / "nowwam_dataset.json").read_text())["info"] == {"gripper": None}


def test_the_frames_are_not_written_into_a_planted_temp_folder(tmp_path):
    """``frames.tmp`` was a fixed name: a link there sent the memmaps into another folder."""
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("keep")
    out = tmp_path / "out"
    _plant(out / "frames.tmp", elsewhere)
    ds = _convert(out)
    assert sorted(p.name for p in elsewhere.iterdir()) == ["keep.txt"]
    assert len(ds) == 5 and not (out / "frames").is_symlink()


def test_a_planted_frames_link_is_replaced_not_followed(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("keep")
    out = tmp_path / "out"
    _plant(out / "frames", elsewhere)
    ds = _convert(out)
    assert sorted(p.name for p in elsewhere.iterdir()) == ["keep.txt"]
    assert len(ds) == 5 and not (out / "frames").is_symlink()


class _Interrupt(Exception):
    pass


def test_a_resumed_cache_does_not_write_through_planted_temp_names(tmp_path, victim):
    calls = []

    def encode(x):
        calls.append(len(x))
        if len(calls) == 2:
            raise _Interrupt
        return x * 2

    kw = dict(cache_id="double", dataset_fingerprint="toy", batch_size=4, progress=False)
    with pytest.raises(_Interrupt):
        build_cache(tmp_path / "caches", torch.arange(12.0).reshape(6, 2), encode, **kw)
    (folder,) = [p for p in (tmp_path / "caches").iterdir() if not p.name.startswith(".")]
    for name in ("progress.json.tmp", "cache_meta.json.tmp"):
        _plant(folder / name, victim)
    cache = build_cache(tmp_path / "caches", torch.arange(12.0).reshape(6, 2), lambda x: x * 2, **kw)
    assert victim.read_text() == VICTIM_TEXT
    assert cache.data["observation", "latent"].tolist() == (torch.arange(12.0).reshape(6, 2) * 2).tolist()


def test_a_cache_progress_file_linked_out_of_the_folder_is_refused(tmp_path, victim):
    def encode(x):
        raise _Interrupt

    kw = dict(cache_id="double", dataset_fingerprint="toy", batch_size=4, progress=False)
    with pytest.raises(_Interrupt):
        build_cache(tmp_path / "caches", torch.arange(12.0).reshape(6, 2), encode, **kw)
    (folder,) = [p for p in (tmp_path / "caches").iterdir() if not p.name.startswith(".")]
    _plant(folder / "progress.json", victim)
    with pytest.raises(UnsafePathError):
        build_cache(tmp_path / "caches", torch.arange(12.0).reshape(6, 2), lambda x: x * 2, **kw)
    assert victim.read_text() == VICTIM_TEXT


def _frames(n=3):
    ep = make_episode(n, 0, size=8)
    return [{k: v[i] for k, v in ep.items()} for i in range(n)]


@pytest.mark.parametrize("video", [False, True])
def test_the_lerobot_writer_does_not_write_through_planted_temp_names(tmp_path, victim, video):
    root = tmp_path / "ds"
    for name in ("meta/info.json.tmp", "meta/tasks.jsonl.tmp", "meta/episodes.jsonl.tmp", "meta/stats.json.tmp",
                 "data/chunk-000/episode_000000.parquet.tmp"):
        _plant(root / name, victim)
    with LeRobotWriter(root, fps=10, camera_features=["image", "wrist_image"], video=video) as w:
        for frame in _frames():
            w.add_frame(frame)
        w.save_episode(task="pick")
    assert victim.read_text() == VICTIM_TEXT
    ds = load_lerobot(root, tmp_path / "out", progress=False)
    assert len(ds) == 3


def test_the_lerobot_writer_refuses_a_video_target_linked_out_of_the_folder(tmp_path, victim):
    root = tmp_path / "ds"
    _plant(root / "videos/chunk-000/image/episode_000000.mp4", victim)
    with pytest.raises(UnsafePathError):
        with LeRobotWriter(root, fps=10, camera_features=["image", "wrist_image"], video=True) as w:
            for frame in _frames():
                w.add_frame(frame)
            w.save_episode(task="pick")
    assert victim.read_text() == VICTIM_TEXT


def test_an_unfinished_cache_whose_data_folder_is_a_link_is_not_resumed_into_it(tmp_path):
    kw = dict(cache_id="double", dataset_fingerprint="toy", batch_size=4, progress=False)

    def encode(x):
        raise _Interrupt

    with pytest.raises(_Interrupt):
        build_cache(tmp_path / "caches", torch.arange(12.0).reshape(6, 2), encode, **kw)
    (folder,) = [p for p in (tmp_path / "caches").iterdir() if not p.name.startswith(".")]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    _plant(folder / "data", elsewhere)
    with pytest.raises(CacheMismatchError, match="symlink"):
        build_cache(tmp_path / "caches", torch.arange(12.0).reshape(6, 2), lambda x: x * 2, **kw)
    assert list(elsewhere.iterdir()) == []
