"""The memory-mapped storage under a converted dataset or a latent cache.

Both :class:`~nowwam.data.FrameDataset` and :class:`~nowwam.data.LatentCache`
keep their arrays in a :class:`~tensordict.TensorDict` saved with
``memmap()``: one ``.memmap`` file per key plus ``meta.json`` files. Their JSON
sidecars record the size of every ``.memmap`` file (:func:`memmap_file_sizes`)
and the folder is checked against that record (:func:`verify_memmap`) before
it is mapped, since a truncated file would otherwise read as zeros.

Such a folder may come from someone else (a ``--cache`` shared by a cluster, a
conversion on a shared disk), so it is opened with :func:`load_memmap_checked`
only: tensordict's ``load_memmap`` would by default unpickle a non-tensor
entry's ``other.pickle``, which runs whatever code the file names. The folder
may hold only ``.memmap`` arrays and ``meta.json`` files, none of them a link,
each array exactly as large as its ``meta.json`` declares; it is then loaded
with ``allow_pickle=False``.
"""
from __future__ import annotations

import json
import math
import os
import stat
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey

__all__ = [
    "DatasetMismatchError",
    "UnsafeMemmapError",
    "check_memmap_folder",
    "key_to_str",
    "load_memmap_checked",
    "memmap_file_sizes",
    "verify_memmap",
]


class DatasetMismatchError(RuntimeError):
    """A converted dataset or cache on disk does not match what was asked for."""


class UnsafeMemmapError(DatasetMismatchError):
    """A memory-mapped folder holds something nowwam never writes (a pickle, a link, an oversized declaration)."""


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


def _check_declared_sizes(meta_path: Path, where: str) -> None:
    """Every array ``meta.json`` declares is exactly as large as its ``.memmap`` file."""
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise DatasetMismatchError(f"{where}: unreadable {meta_path}: {err}") from err
    if not isinstance(meta, dict):
        raise DatasetMismatchError(f"{where}: {meta_path} is not a JSON object.")
    for name, entry in meta.items():
        if not isinstance(entry, dict) or "dtype" not in entry or "shape" not in entry:
            continue  # a nested TensorDict (its own meta.json is checked) or TensorDict's own fields
        dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
        shape = entry["shape"]
        if not isinstance(dtype, torch.dtype) or not isinstance(shape, list) or \
                not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
            raise UnsafeMemmapError(f"{where}: {meta_path} declares entry {name!r} with dtype {entry['dtype']!r} "
                                    f"and shape {shape!r}, which nowwam never writes.")
        if entry.get("is_nested"):
            raise UnsafeMemmapError(f"{where}: {meta_path} declares a nested tensor {name!r}; nowwam writes none.")
        nbytes = math.prod(shape) * dtype.itemsize
        array = meta_path.parent / f"{name}.memmap"
        have = array.stat().st_size if array.is_file() else 0
        if nbytes != have:
            raise UnsafeMemmapError(f"{where}: {meta_path} declares {name!r} as {shape} {dtype} ({nbytes} bytes) but "
                                    f"{array} holds {have} bytes; the folder is damaged or was altered.")


def check_memmap_folder(folder: str | os.PathLike, where: str) -> None:
    """Refuse a memory-mapped folder holding anything but plain ``.memmap`` arrays and ``meta.json`` files.

    ``folder`` itself may be a link (a conversion kept on another disk); nothing
    inside it may be. A pickle (``other.pickle`` of a non-tensor entry) is named
    as such: loading it could run code.

    Raises:
        UnsafeMemmapError: naming the offending file.
    """
    folder = Path(folder)
    for parent, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = Path(parent) / name
            mode = os.lstat(path).st_mode
            if stat.S_ISLNK(mode):
                raise UnsafeMemmapError(f"{where}: {path} is a symlink (to {os.readlink(path)}); a memory-mapped "
                                        "folder holds its own files, so it is refused.")
            if stat.S_ISDIR(mode):
                continue
            if name.endswith(".pickle"):
                raise UnsafeMemmapError(f"{where}: {path} is a pickled entry, which nowwam never writes and which "
                                        "could run code when loaded; the folder was altered, so it is refused.")
            if not stat.S_ISREG(mode) or not (name.endswith(".memmap") or name == "meta.json"):
                raise UnsafeMemmapError(f"{where}: unexpected file {path} in a memory-mapped folder (only .memmap "
                                        "arrays and meta.json belong there); refused.")
            if name == "meta.json":
                _check_declared_sizes(path, where)


def load_memmap_checked(folder: str | os.PathLike, where: str) -> TensorDict:
    """``TensorDict.load_memmap(folder)`` that never unpickles, after :func:`check_memmap_folder`.

    Args:
        folder: the memmapped TensorDict's folder.
        where: what it belongs to, for messages (``"LatentCache cache/vae-..."``).

    Raises:
        UnsafeMemmapError: the folder holds a pickle, a link, an unexpected file, or an array whose
            size differs from its declaration.
        DatasetMismatchError: tensordict cannot load it (the message names the folder).

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "td"
        >>> _ = TensorDict({"a": torch.arange(3)}, [3]).memmap(folder)
        >>> load_memmap_checked(folder, "demo")["a"].tolist()
        [0, 1, 2]
        >>> (folder / "other.pickle").write_bytes(b"")
        0
        >>> load_memmap_checked(folder, "demo")
        Traceback (most recent call last):
        ...
        nowwam.data.memmap_storage.UnsafeMemmapError: demo: .../other.pickle is a pickled entry, ...
    """
    folder = Path(folder)
    if not (folder / "meta.json").is_file():
        raise DatasetMismatchError(f"{where}: {folder / 'meta.json'} is missing; {folder} is not a memory-mapped folder.")
    check_memmap_folder(folder, where)
    try:
        return TensorDict.load_memmap(folder, allow_pickle=False)
    except Exception as err:
        raise DatasetMismatchError(f"{where}: cannot load {folder} (damaged?): {type(err).__name__}: {err}") from err
