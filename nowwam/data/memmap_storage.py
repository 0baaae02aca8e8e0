"""The memory-mapped storage under a converted dataset or a latent cache.

Both :class:`~nowwam.data.FrameDataset` and :class:`~nowwam.data.LatentCache`
keep their arrays in a :class:`~tensordict.TensorDict` saved with
``memmap()``: one ``.memmap`` file per key plus ``meta.json`` files. Their JSON
sidecars record the size of every ``.memmap`` file (:func:`memmap_file_sizes`)
and the folder is checked against that record (:func:`verify_memmap`) before
it is mapped, since a truncated file would otherwise read as zeros.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from tensordict.utils import NestedKey

__all__ = ["DatasetMismatchError", "key_to_str", "memmap_file_sizes", "verify_memmap"]


class DatasetMismatchError(RuntimeError):
    """A converted dataset or cache on disk does not match what was asked for."""


def key_to_str(key: NestedKey) -> str:
    """Dotted string form of a nested key, used in JSON sidecars.

    Examples:
        >>> key_to_str(("observation", "image")), key_to_str("action")
        ('observation.image', 'action')
    """
    return key if isinstance(key, str) else ".".join(key)


def _str_to_key(name: str) -> NestedKey:
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts



def memmap_file_sizes(folder: str | os.PathLike) -> dict[str, int]:
    """``{relative path: size}`` of every ``.memmap`` file under ``folder``."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*.memmap"))}


def verify_memmap(folder: str | os.PathLike, expected: Mapping[str, int], where: str) -> None:
    """Check the ``.memmap`` files under ``folder`` against recorded sizes.

    Must run *before* ``TensorDict.load_memmap``: that call maps files with
    their declared shape and silently zero-extends a truncated file, so a
    damaged copy would read as zeros instead of failing.

    Raises:
        DatasetMismatchError: naming the missing, extra or resized file.
    """
    have = memmap_file_sizes(folder)
    for rel, size in expected.items():
        if rel not in have:
            raise DatasetMismatchError(f"{where}: data file {Path(folder) / rel} is missing.")
        if have[rel] != size:
            raise DatasetMismatchError(f"{where}: data file {Path(folder) / rel} has {have[rel]} bytes, expected {size} (truncated or damaged).")
    extra = sorted(set(have) - set(expected))
    if extra:
        raise DatasetMismatchError(f"{where}: unexpected data files {extra} in {folder}.")
