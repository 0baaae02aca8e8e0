"""Crash-safe checkpoints: atomic writes, keep-last-N, newest-valid lookup."""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = ["atomic_save", "save_checkpoint", "latest_checkpoint", "load_checkpoint"]

_NAME = re.compile(r"^step_(\d+)\.pt$")


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temp file in the same folder, fsync, then rename.

    A crash at any point leaves either the old file or the new one, never a
    half-written file under ``path``.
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
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_checkpoint(state: dict[str, Any], directory: str | os.PathLike, step: int, keep_last: int = 3) -> Path:
    """Write ``step_<step>.pt`` atomically and delete all but the newest ``keep_last``."""
    directory = Path(directory)
    path = atomic_save(state, directory / f"step_{step:08d}.pt")
    if keep_last > 0:
        for old in _checkpoints(directory)[:-keep_last]:
            old.unlink(missing_ok=True)
    return path


def _checkpoints(directory: Path) -> list[Path]:
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | os.PathLike) -> Path | None:
    """The newest ``step_*.pt`` in ``directory`` (None when there is none)."""
    found = _checkpoints(Path(directory))
    return found[-1] if found else None


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, with a clear error if it is unreadable."""
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # noqa: BLE001 - re-raised with the path
        raise RuntimeError(f"could not read checkpoint {str(path)!r}: {err}") from err
