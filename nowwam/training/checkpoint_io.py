"""Single-file checkpoint I/O, below both checkpoint formats: the error type, the atomic write, the ``.pt`` reader.

:mod:`nowwam.training.checkpoint` (one ``step_<N>.pt`` file per checkpoint,
and the folder policy: rotation, newest valid) and
:mod:`nowwam.training.checkpoint_sharded` (``step_<N>.dcp`` folders, whose
``trainer.pt`` part is one such file) both build on this module, so neither
imports the other's internals.

Files are read with ``torch.load(weights_only=True)``: tensors, numbers,
strings, plain containers and numeric numpy arrays only, so a file someone sent
you cannot run code when it is opened.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from nowwam.safe_load import NUMPY_ARRAY_GLOBALS
from nowwam.safe_write import create_temp_beside

__all__ = ["CheckpointError", "atomic_save", "read_checkpoint_file"]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read (corrupt, truncated, not a checkpoint, or holding pickled code)."""


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a unique temp file in the same folder, fsync, then rename.

    A crash at any point leaves either the old file or the new one, never a
    half-written file under ``path`` (a leftover ``.<name>.*.tmp`` is removed by
    :func:`~nowwam.training.checkpoint.clean_stale_temp_files`). A write error
    (e.g. a full disk) is raised as an ``OSError`` naming ``path``. The file gets
    the mode ``open()`` would give it (``0o666`` less the umask), not ``0600``,
    so a colleague sharing the run folder can read it.

    Examples:
        >>> folder = Path(tempfile.mkdtemp())
        >>> read_checkpoint_file(atomic_save({"step": 1}, folder / "a.pt"))
        {'step': 1}
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = create_temp_beside(path)  # unlike mkstemp's 0600, honours the umask as open() does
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


def read_checkpoint_file(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read one checkpoint file (a dict) without unpickling code.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is corrupt, truncated, not a dict, or holds
            Python objects other than tensors and plain containers.
    """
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
