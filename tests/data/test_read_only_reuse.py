"""A finished cache or conversion on read-only storage (or another user's) is reused without a lock (issue 21.6).

The lock beside a build exists so that one process builds and the others wait
and reuse it; a finished build is looked for first, and only a build takes the
lock (and looks again inside it). Tests run as root in CI, where ``chmod``
does not stop a write, so the lock's creation is made to fail the way it does
on a read-only mount (``EROFS``); the ``chmod`` variant runs where it means
something.
"""
from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import pytest
import torch

from data_helpers import write_lerobot
from nowwam.data import build_cache, load_lerobot
from nowwam.folder_lock import FolderLock, lock_path_beside


def _cache(root: Path):
    return build_cache(root, torch.arange(12.0).reshape(6, 2), lambda x: x * 2, cache_id="double",
                       dataset_fingerprint="toy", batch_size=4, progress=False)


def _listing(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


def _refuse_locks(monkeypatch) -> None:
    """Every lock file creation fails as it does on a read-only file system."""
    def refuse(self, wait=False):
        raise OSError(errno.EROFS, f"cannot create the lock file {self.path} of the {self.what}: Read-only file system")

    monkeypatch.setattr(FolderLock, "acquire", refuse)


def _convert(tmp_path, episodes, **kw):
    src = tmp_path / "src"
    if not src.exists():
        for frames, _ in episodes:  # a LIBERO gripper in [-1, 1], so that its convention is recorded
            frames["actions"][:, -1] = torch.where(frames["actions"][:, -1] > 0, 1.0, -1.0)
        write_lerobot(src, episodes)
    return load_lerobot(src, tmp_path / "out", progress=False, **kw)


def test_a_finished_cache_on_read_only_storage_is_reused(tmp_path, monkeypatch):
    built = _cache(tmp_path)
    before = _listing(tmp_path)

    _refuse_locks(monkeypatch)
    again = _cache(tmp_path)
    assert again.path == built.path and torch.equal(again.data["observation", "latent"], built.data["observation", "latent"])
    assert _listing(tmp_path) == before  # nothing written


def test_an_unfinished_cache_still_needs_the_lock(tmp_path, monkeypatch):
    """Only a finished build is reused without the lock: building (or resuming) takes it."""
    _refuse_locks(monkeypatch)
    with pytest.raises(OSError, match="lock file"):
        _cache(tmp_path)


def test_a_finished_conversion_on_read_only_storage_is_reused(tmp_path, episodes, monkeypatch):
    built = _convert(tmp_path, episodes, gripper="auto")
    before = _listing(tmp_path / "out")

    _refuse_locks(monkeypatch)
    again = _convert(tmp_path, episodes, gripper="auto")
    assert len(again) == len(built) and again.info["gripper"] == built.info["gripper"]
    assert _listing(tmp_path / "out") == before


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root writes through chmod; the EROFS tests above cover that case")
def test_a_finished_conversion_in_a_chmod_read_only_folder_is_reused(tmp_path, episodes):
    built = _convert(tmp_path, episodes)
    lock_path_beside(tmp_path / "out").unlink()
    folders = [tmp_path, *[p for p in (tmp_path / "out").rglob("*") if p.is_dir()], tmp_path / "out"]
    for folder in folders:
        folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        assert len(_convert(tmp_path, episodes)) == len(built)
    finally:
        for folder in folders:
            folder.chmod(stat.S_IRWXU)
