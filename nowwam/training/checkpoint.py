"""Crash-safe checkpoints: atomic writes, keep-last-N, newest-valid lookup, pickle-free loading.

Checkpoints are read with ``torch.load(weights_only=True)``: tensors, numbers,
strings, plain containers and numeric numpy arrays only, so a file someone sent
you cannot run code when it is opened.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterator

import torch

from nowwam.safe_load import NUMPY_ARRAY_GLOBALS

__all__ = [
    "atomic_save",
    "save_checkpoint",
    "latest_checkpoint",
    "latest_valid_checkpoint",
    "load_checkpoint",
    "clean_stale_temp_files",
    "rotate_checkpoints",
    "nonfinite_entries",
    "CheckpointError",
]

_NAME = re.compile(r"^step_(\d+)\.(pt|dcp)$")  # .dcp: a sharded (FSDP) checkpoint folder
_TEMP = re.compile(r"^\..+\.tmp$")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read (corrupt, truncated, not a checkpoint, or holding pickled code)."""


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temp file in the same folder, fsync, then rename.

    A crash at any point leaves either the old file or the new one, never a
    half-written file under ``path`` (a leftover ``.<name>.*.tmp`` is removed by
    :func:`clean_stale_temp_files`). A write error (e.g. a full disk) is raised
    as an ``OSError`` naming ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        _unlink_quietly(tmp)
        raise OSError(err.errno, f"could not write {path}: {err.strerror or err}") from err
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return path


def _unlink_quietly(path: str | Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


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
                            *, quarantine: bool = True) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint in ``directory`` and its state (None when there is none).

    An unreadable one is skipped with a warning naming it; with ``quarantine`` it
    is renamed ``<name>.corrupt`` so that keep-last rotation no longer counts it.
    A sharded checkpoint (``step_<N>.dcp`` folder) is verified against its
    manifest and its state is the small ``trainer.pt`` part, with
    ``"sharded_checkpoint"`` naming the folder (the tensors are loaded
    collectively by the trainer).
    """
    for path in reversed(_checkpoints(Path(directory))):
        try:
            if path.is_dir():
                from nowwam.training.checkpoint_sharded import check_sharded_checkpoint  # noqa: PLC0415 - cycle

                return path, check_sharded_checkpoint(path)
            return path, load_checkpoint(path, map_location)
        except (CheckpointError, FileNotFoundError) as err:
            note = ""
            if quarantine and path.exists():
                aside = path.with_name(path.name + ".corrupt")
                try:
                    os.replace(path, aside)
                    note = f"; renamed it to {aside.name}"
                except OSError:
                    pass
            warnings.warn(f"skipping unreadable checkpoint {path}{note} ({err.__cause__ or err}); "
                          f"falling back to an older one", RuntimeWarning, stacklevel=2)
    return None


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
        from nowwam.training.checkpoint_sharded import load_sharded_as_full  # noqa: PLC0415 - cycle

        return load_sharded_as_full(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"no checkpoint file at {str(path)!r}")
    try:
        # numeric numpy arrays allowed (exactly those classes): older checkpoints stored numpy's RNG state so
        with torch.serialization.safe_globals(NUMPY_ARRAY_GLOBALS):
            state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - re-raised with the path
        what = str(err).splitlines()
        reason = next((line.strip() for line in what if "Unsupported global" in line), what[0] if what else repr(err))
        raise CheckpointError(f"could not read checkpoint {str(path)!r}: {reason}") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"{str(path)!r} is not a checkpoint: it holds a {type(state).__name__}, not a dict")
    return state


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
