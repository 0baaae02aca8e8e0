"""The run folder's life cycle: writable at start, one run per folder, leftovers of a kill removed.

A training run owns ``out_dir``: its checkpoints, config and loss curve. A
fresh run (``train.resume=false``) in a folder that already holds checkpoints
would mix two runs (keep-last rotation would then delete the new run's files),
so it is refused, or, with ``train.used_out_dir=move_aside``, the old run is
first moved to ``<out_dir>.old-<time>``.
"""
from __future__ import annotations

import os
import time
import warnings
from pathlib import Path

from nowwam.training.checkpoint import _checkpoints, clean_stale_temp_files

__all__ = ["RunFolderInUseError", "check_writable", "prepare_run_dir"]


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


def prepare_run_dir(out_dir: str | os.PathLike, *, resume: bool, used_out_dir: str = "refuse") -> Path | None:
    """Get ``out_dir`` ready for a run (call before writing anything in it).

    Checks that it is writable, removes temp files of an interrupted checkpoint
    write and, for a fresh run, refuses a folder holding checkpoints or moves
    the old run aside (``used_out_dir="move_aside"``).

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
        os.replace(out, moved)
        warnings.warn(f"moved the previous run in {out} to {moved}", RuntimeWarning, stacklevel=2)
    check_writable(ckpt_dir)
    return moved
