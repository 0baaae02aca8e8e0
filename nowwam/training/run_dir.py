"""The run folder's life cycle: writable at start, one run per folder, leftovers of a kill removed.

A training run owns ``out_dir``: its checkpoints, config and loss curve. A
fresh run (``train.resume=false``) in a folder that already holds checkpoints
would mix two runs (keep-last rotation would then delete the new run's files),
so it is refused, or, with ``train.used_out_dir=move_aside``, the old run is
first moved to ``<out_dir>.old-<time>``.

Two processes in one folder (orphaned ``torchrun`` workers of a killed launcher
still writing checkpoints while a resume starts) are kept apart by
:func:`lock_run_dir`: an exclusive :class:`~nowwam.folder_lock.FolderLock` on
``<out_dir>/.lock`` held for the whole run, which names its holder to the
second process and is taken over once its holder has died. The lock file is
no part of a run: a folder holding only it is not a used folder, and moving a
run aside leaves it in place (still held).
"""
from __future__ import annotations

import os
import time
import warnings
from pathlib import Path
from typing import Callable, TypeVar

import torch.distributed as dist

from nowwam.folder_lock import FolderBusyError, FolderLock
from nowwam.training.checkpoint import _checkpoints, clean_stale_temp_files

__all__ = ["RunFolderInUseError", "LOCK_NAME", "USED_OUT_DIR_POLICIES", "check_writable", "lock_run_dir", "on_main_rank",
           "prepare_run_dir"]

#: ``train.used_out_dir`` values: a fresh run in a folder with checkpoints is refused, or the old run moved aside
USED_OUT_DIR_POLICIES = ("refuse", "move_aside")

#: the run folder's lock file (see :func:`lock_run_dir`)
LOCK_NAME = ".lock"
T = TypeVar("T")


class RunFolderInUseError(FileExistsError):
    """A fresh run was asked for in a folder that holds another run's checkpoints."""


def check_writable(folder: str | os.PathLike) -> Path:
    """Create ``folder`` and write, sync and delete a probe file in it; raise naming the folder if that fails."""
    folder = Path(folder)
    probe = folder / f".write_test_{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as f:
            f.write(b"ok")
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
    except OSError as err:
        raise PermissionError(err.errno, f"output folder {folder} is not writable ({err.strerror or err}); "
                                         "choose another --out / train.out_dir") from err
    return folder


def prepare_run_dir(out_dir: str | os.PathLike, *, resume: bool, used_out_dir: str = "refuse",
                    locked: bool = False) -> Path | None:
    """Get ``out_dir`` ready for a run (call before writing anything in it).

    Checks that it is writable, removes temp files of an interrupted checkpoint
    write and, for a fresh run, refuses a folder holding checkpoints or moves
    the old run aside (``used_out_dir="move_aside"``). Unless the caller holds
    the folder's lock (``locked=True``, as the trainer does), the lock is
    taken for the preparation: a folder a live run holds is refused
    (:class:`~nowwam.folder_lock.FolderBusyError`) before its in-flight temp
    files could be removed.

    Returns:
        where the old run was moved, or None.

    Examples:
        >>> import tempfile
        >>> from nowwam.training.checkpoint import save_checkpoint
        >>> out = Path(tempfile.mkdtemp()) / "run"
        >>> _ = save_checkpoint({"step": 1}, out / "checkpoints", 1)
        >>> prepare_run_dir(out, resume=False)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        nowwam.training.run_dir.RunFolderInUseError: ... already holds a training run ...
        >>> moved = prepare_run_dir(out, resume=False, used_out_dir="move_aside")
        >>> (moved / "checkpoints" / "step_00000001.pt").exists(), list((out / "checkpoints").iterdir())
        (True, [])
    """
    if used_out_dir not in USED_OUT_DIR_POLICIES:
        raise ValueError(f"train.used_out_dir must be one of {USED_OUT_DIR_POLICIES}, got {used_out_dir!r}")
    if not locked:
        lock = lock_run_dir(out_dir)
        try:
            return prepare_run_dir(out_dir, resume=resume, used_out_dir=used_out_dir, locked=True)
        finally:
            lock.release()
    out = Path(out_dir)
    ckpt_dir = out / "checkpoints"
    check_writable(out)
    clean_stale_temp_files(ckpt_dir)
    moved = None
    existing = _checkpoints(ckpt_dir)
    if existing and not resume:
        if used_out_dir != "move_aside":
            raise RunFolderInUseError(
                f"{out} already holds a training run ({len(existing)} checkpoint(s), newest {existing[-1].name}); "
                "a fresh run (train.resume=false) there would mix the two. Use another --out / train.out_dir, "
                "train.resume=true to continue that run, or train.used_out_dir=move_aside to move it to "
                f"{out.name}.old-<time>/ first."
            )
        moved = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        n = 1
        while moved.exists():
            moved, n = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}-{n}"), n + 1
        moved.mkdir()
        for child in out.iterdir():  # all but the lock, which this process holds in place
            if child.name != LOCK_NAME:
                os.replace(child, moved / child.name)
        warnings.warn(f"moved the previous run in {out} to {moved}", RuntimeWarning, stacklevel=2)
    check_writable(ckpt_dir)
    return moved


def lock_run_dir(out_dir: str | os.PathLike) -> FolderLock:
    """Take the run folder's exclusive lock, or raise :class:`~nowwam.folder_lock.FolderBusyError` naming the holder.

    Call on one process per run (under ``torchrun`` rank 0, through
    :func:`on_main_rank`); hold it until the run ends (``release()``).

    Examples:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> lock = lock_run_dir(run)
        >>> lock.held, (run / LOCK_NAME).is_file()
        (True, True)
        >>> lock.release()
    """
    out = check_writable(out_dir)
    return FolderLock(out / LOCK_NAME, f"run folder {out}").acquire(wait=False)


#: errors of rank 0 that every rank raises as such (others become RuntimeError naming rank 0)
_SHARED_ERRORS = {e.__name__: e for e in (FolderBusyError, RunFolderInUseError, PermissionError, FileExistsError)}


def on_main_rank(fn: Callable[[], T]) -> T | None:
    """Run ``fn`` on rank 0 only; if it fails, every rank raises (no rank waits forever in a later collective).

    Without a process group (one process) this is ``fn()``. With one, rank 0's
    outcome is broadcast (a short message, between this run's own processes):
    rank 0 re-raises its error, the other ranks raise one of the same type
    with the same message. Returns ``fn()``'s result on rank 0, None elsewhere.

    Examples:
        >>> on_main_rank(lambda: 3)
        3
    """
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return fn()
    result, failure, box = None, None, [None]
    if dist.get_rank() == 0:
        try:
            result = fn()
        except Exception as err:  # noqa: BLE001 - shared with the other ranks, then re-raised
            failure = err
            box = [(type(err).__name__, str(err))]
    dist.broadcast_object_list(box, src=0)
    if failure is not None:
        raise failure
    if box[0] is not None:
        name, message = box[0]
        if name in _SHARED_ERRORS:
            raise _SHARED_ERRORS[name](message)
        raise RuntimeError(f"rank 0: {name}: {message}")
    return result
