"""A conversion at the users' scale (issue 23, item 5): resumes per episode, reports frames/s + ETA, checks the disk."""
from __future__ import annotations

import errno
import logging
import os
import subprocess
import sys
from collections import namedtuple
from pathlib import Path

import pytest
import torch

from data_helpers import make_episode, write_lerobot
from nowwam.data import conversion_progress, load_datasets

HERE = Path(__file__).parent
REPO = HERE.parent.parent
KILL_AT = 4  # the conversion dies (SIGKILL) while reading this episode

_KILLER = """
import os, signal, sys
sys.path.insert(0, {here!r})
from nowwam.data import conversion_progress, lerobot, load_datasets
conversion_progress._JOURNAL_EVERY_S = 0.0  # journal every episode, so the kill point is known
real = lerobot.read_lerobot_episode
def dying(root, e, **kw):
    if e == {kill}:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(root, e, **kw)
lerobot.read_lerobot_episode = dying
load_datasets([{src!r}], {out!r}, key_map="physical-intelligence", gripper=None, progress=False)
"""


def _source(tmp_path):
    return write_lerobot(tmp_path / "src", [(make_episode(5 + e, e, size=8), f"task {e % 2}") for e in range(7)])


def test_conversion_killed_half_way_resumes_per_episode(tmp_path, monkeypatch):
    src, out = _source(tmp_path), tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    run = subprocess.run([sys.executable, "-c", _KILLER.format(here=str(HERE), kill=KILL_AT, src=str(src), out=str(out))],
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == -9, run.stderr
    assert not (out / "nowwam_dataset.json").exists()
    assert len(list(out.glob(".frames.*.partial"))) == 1

    from nowwam.data import lerobot

    read, real = [], lerobot.read_lerobot_episode
    monkeypatch.setattr(lerobot, "read_lerobot_episode", lambda root, e, **kw: (read.append(e), real(root, e, **kw))[1])
    ds = load_datasets([src], out, key_map="physical-intelligence", gripper=None, progress=False)
    assert read == list(range(KILL_AT, 7))  # the episodes before the kill are not read again
    assert not list(out.glob(".frames.*.partial*"))
    fresh = load_datasets([src], tmp_path / "fresh", key_map="physical-intelligence", gripper=None, progress=False)
    assert ds.episodes == fresh.episodes and ds.stats == fresh.stats
    for key in fresh.data.keys(True, True):
        assert torch.equal(ds.data[key], fresh.data[key]), key


def test_progress_reports_frames_per_second_and_eta(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(conversion_progress, "_LOG_EVERY_S", 0.0)
    with caplog.at_level(logging.INFO, logger="nowwam.data.conversion_progress"):
        load_datasets([_source(tmp_path)], tmp_path / "out", key_map="physical-intelligence", gripper=None, progress=False)
    lines = [r.getMessage() for r in caplog.records if r.name == "nowwam.data.conversion_progress"]
    assert len(lines) >= 2 and all("frames/s" in m and "ETA" in m for m in lines)
    assert lines[-1].split(": ", 1)[1].startswith("56/56 frames")


def test_out_of_disk_named_before_writing(tmp_path, monkeypatch):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(conversion_progress.shutil, "disk_usage", lambda path: usage(10_000, 9_000, 1_000))
    out = tmp_path / "out"
    with pytest.raises(OSError, match=r"converting needs .* in .*out but only 1000 B are free") as err:
        load_datasets([_source(tmp_path)], out, key_map="physical-intelligence", gripper=None, progress=False)
    assert err.value.errno == errno.ENOSPC
    needed = int(str(err.value).split("(")[1].split(" >")[0])
    assert needed > 56 * 2 * 3 * 8 * 8  # at least the two cameras of every frame
    assert not list(out.rglob("*.memmap"))  # nothing allocated


def test_a_link_planted_at_the_partial_name_is_not_followed(tmp_path):
    src = _source(tmp_path)
    fp = load_datasets([src], tmp_path / "first", key_map="physical-intelligence", gripper=None, progress=False).fingerprint
    outside, out = tmp_path / "outside", tmp_path / "out"
    outside.mkdir(), out.mkdir()
    (out / f".frames.{fp}.partial").symlink_to(outside, target_is_directory=True)
    (out / f".frames.{fp}.partial.json").write_text('{"fingerprint": "%s", "total_frames": 56, "cursor": 5}' % fp)
    ds = load_datasets([src], out, key_map="physical-intelligence", gripper=None, progress=False)
    assert len(ds) == 56 and not list(outside.iterdir())
    assert not list(out.glob(".frames.*.partial*"))
