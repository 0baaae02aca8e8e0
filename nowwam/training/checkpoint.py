"""The checkpoint folder's policy: keep-last-N rotation, newest-valid lookup, one reader for both formats.

A checkpoint is a ``step_<N>.pt`` file or a sharded ``step_<N>.dcp`` folder
(:mod:`nowwam.training.checkpoint_sharded`); the single-file I/O below both
(atomic write, pickle-free reader, :class:`CheckpointError`) is in
:mod:`nowwam.training.checkpoint_io`. :func:`read_checkpoint_state` is the one
place that tells the two formats apart.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import torch

from nowwam.training.checkpoint_io import CheckpointError, atomic_save, read_checkpoint_file
from nowwam.training.checkpoint_sharded import check_sharded_checkpoint, load_sharded_as_full, read_trainer_state

__all__ = [
    "atomic_save",
    "save_checkpoint",
    "latest_checkpoint",
    "latest_valid_checkpoint",
    "load_checkpoint",
    "read_checkpoint_state",
    "clean_stale_temp_files",
    "rotate_checkpoints",
    "nonfinite_entries",
    "CheckpointError",
]

_NAME = re.compile(r"^step_(\d+)\.(pt|dcp)$")  # .dcp: a sharded (FSDP) checkpoint folder
_TEMP = re.compile(r"^\..+\.tmp$")


def save_checkpoint(state: dict[str, Any], directory: str | os.PathLike, step: int, keep_last: int = 3) -> Path:
    """Write ``step_<step>.pt`` atomically and delete all but the newest ``keep_last`` (0 keeps all).

    The file just written is never deleted.
    """
    directory = Path(directory)
    path = atomic_save(state, directory / f"step_{step:08d}.pt")
    rotate_checkpoints(directory, keep_last, keep=path)
    return path


def rotate_checkpoints(directory: str | os.PathLike, keep_last: int, keep: Path | None = None) -> None:
    """Delete all but the newest ``keep_last`` checkpoints (files or sharded folders); never ``keep``."""
    if keep_last <= 0:
        return
    for old in _checkpoints(Path(directory))[:-keep_last]:
        if old == keep:
            continue
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)


def _checkpoints(directory: Path) -> list[Path]:
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | os.PathLike) -> Path | None:
    """The newest ``step_*.pt`` in ``directory`` (None when there is none); see :func:`latest_valid_checkpoint`."""
    found = _checkpoints(Path(directory))
    return found[-1] if found else None


def latest_valid_checkpoint(directory: str | os.PathLike, map_location: str | torch.device = "cpu",
                            *, quarantine: bool = True,
                            check: Callable[[dict[str, Any]], None] | None = None,
                            ) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint in ``directory`` and its state (None when there is none).

    An unreadable one is skipped with a warning naming it; with ``quarantine`` it
    is renamed ``<name>.corrupt`` so that keep-last rotation no longer counts it.
    A sharded checkpoint (``step_<N>.dcp`` folder) is verified against its
    manifest and its state is the small ``trainer.pt`` part, with
    ``"sharded_checkpoint"`` naming the folder (the tensors are loaded
    collectively by the trainer). ``check(state)`` may raise
    :class:`CheckpointError` for a file that loads but holds a broken block
    (the trainer checks its RNG and sampler states so): that checkpoint is
    skipped the same way.
    """
    for path in reversed(_checkpoints(Path(directory))):
        checked = False
        try:
            state = read_checkpoint_state(path, map_location)
            checked = check is not None
            if checked:
                check(state)
            return path, state
        except (CheckpointError, FileNotFoundError) as err:
            reason = err if checked else (err.__cause__ or err)  # the check's own message names the block
            note = ""
            if quarantine and path.exists():
                aside = path.with_name(path.name + ".corrupt")
                try:
                    os.replace(path, aside)
                    note = f"; renamed it to {aside.name}"
                except OSError:
                    pass
            warnings.warn(f"skipping unreadable checkpoint {path}{note} ({reason}); "
                          f"falling back to an older one", RuntimeWarning, stacklevel=2)
    return None


def read_checkpoint_state(path: str | os.PathLike, map_location: str | torch.device = "cpu", *,
                          verify: bool = True) -> dict[str, Any]:
    """The state to resume from: a ``.pt`` file's dict, or a ``.dcp`` folder's ``trainer.pt`` part.

    The sharded state carries ``"sharded_checkpoint"`` (the folder); its
    tensors are loaded collectively later. ``verify=False`` skips the manifest
    check of a folder another process has verified already.

    Raises:
        FileNotFoundError, CheckpointError: as :func:`load_checkpoint`.
    """
    path = Path(path)
    if path.is_dir() and path.name.endswith(".dcp"):
        return check_sharded_checkpoint(path) if verify else read_trainer_state(path)
    return read_checkpoint_file(path, map_location)


def clean_stale_temp_files(directory: str | os.PathLike) -> list[Path]:
    """Remove the ``.<name>.*.tmp`` files (and sharded-save folders) a killed save left in ``directory``."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.iterdir() if _TEMP.match(p.name)]
    for p in stale:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    if stale:
        warnings.warn(f"removed {len(stale)} temp file(s) left by an interrupted checkpoint write in {directory}: "
                      f"{', '.join(p.name for p in stale)}", RuntimeWarning, stacklevel=2)
    return stale


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` without unpickling code.

    A sharded ``step_<N>.dcp`` folder is read whole in this process
    (:func:`~nowwam.training.checkpoint_sharded.load_sharded_as_full`), in the
    same layout, without its optimiser state.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is corrupt, truncated, not a checkpoint, or
            holds Python objects other than tensors and plain containers.
    """
    if Path(path).is_dir() and Path(path).name.endswith(".dcp"):  # a sharded (FSDP) checkpoint: gather it here
        return load_sharded_as_full(path)
    return read_checkpoint_file(path, map_location)


def _tensors(obj: Any, prefix: str = "") -> Iterator[tuple[str, torch.Tensor]]:
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _tensors(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _tensors(v, f"{prefix}[{i}]")


def nonfinite_entries(state: Any, limit: int = 5) -> list[str]:
    """Names of (up to ``limit``) floating tensors or floats in ``state`` holding NaN or inf.

    Examples:
        >>> nonfinite_entries({"w": torch.ones(2), "b": torch.tensor([float("nan")]), "lr": 1e-3})
        ['b']
    """
    bad = []
    for name, t in _tensors(state):
        if torch.is_floating_point(t) and not bool(torch.isfinite(t).all()):
            bad.append(name)
            if len(bad) >= limit:
                break
    if isinstance(state, dict):
        bad += [k for k, v in state.items() if isinstance(v, float) and not math.isfinite(v)][: limit - len(bad)]
    return bad
