"""Fingerprints of a dataset's source files, to detect a stale conversion."""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["files_fingerprint"]

#: Bytes hashed at the start and at the end of a large file.
_EDGE_BLOCK = 1 << 16
#: Bytes hashed at each of the evenly spaced sample points inside a large file.
_SAMPLE_BLOCK = 1 << 12
#: Number of evenly spaced sample points inside a large file.
_SAMPLES = 16
#: Files smaller than this are hashed in full.
_FULL_HASH_BELOW = 1 << 20


def _relative_to(path: Path, root: Path) -> Path:
    """``path`` relative to ``root``.

    An absolute ``path`` is taken as is; a relative one is read relative to
    ``root`` if that file exists, else relative to the working directory (a
    reader given the relative root ``"data/libero"`` passes
    ``"data/libero/meta/info.json"``).

    The path is compared with ``root`` as written first, links not followed:
    in the hub's cache (``snapshot_download()`` without ``local_dir``) every
    file under ``snapshots/<rev>/`` is a symlink into ``blobs/``, outside the
    root. Only then are both resolved (a root given through a link).
    """
    if not path.is_absolute() and (root / path).is_file():
        return path
    for candidate, base in ((Path(os.path.abspath(path)), Path(os.path.abspath(root))), (path.resolve(), root.resolve())):
        try:
            return candidate.relative_to(base)
        except ValueError:
            continue
    raise ValueError(f"files_fingerprint: {path} is not under the dataset root {root}.")


def files_fingerprint(root: str | os.PathLike, files: Iterable[str | os.PathLike], extra: Any = None) -> str:
    """Fingerprint of a set of files under ``root``, to detect a stale conversion.

    For every file, exactly this is hashed:

    * its path relative to ``root`` (``root`` and the files may be given as
      absolute paths or relative to the working directory; a file may be a
      symlink, as in the hub's cache layout, and then the file it points to
      is read, as below),
    * its size in bytes and its modification time ``st_mtime_ns`` (of the
      file a symlink points to: a new revision's blob changes them),
    * its content: in full for a file under 1 MiB (metadata such as
      ``info.json``); for a larger file (parquet, mp4, hdf5) the first and the
      last 64 KiB plus 16 blocks of 4 KiB at evenly spaced offsets.

    Any edit through the file system updates ``st_mtime_ns``, so an edit that
    keeps the size is detected even where it falls between the sampled
    blocks; the sampled blocks also catch edits whose writer restored the
    modification time. A plain copy (``cp`` without ``-p``) changes the
    modification time and therefore the fingerprint: the copy is converted
    once more, which is slower but never serves stale frames. ``extra`` (any
    JSON-serialisable value, e.g. the read options) is hashed too.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "a.txt").write_text("hello")
        >>> fp = files_fingerprint(d, ["a.txt"])
        >>> _ = (d / "a.txt").write_text("hellO")
        >>> fp == files_fingerprint(d, ["a.txt"])
        False
    """
    root = Path(root)
    h = hashlib.sha256()
    rels = sorted({str(_relative_to(Path(f), root)) for f in files})
    for rel in rels:
        path = root / rel
        if not path.is_file():
            raise FileNotFoundError(f"files_fingerprint: missing file {path}.")
        st = path.stat()
        size = st.st_size
        h.update(f"{rel}\0{size}\0{st.st_mtime_ns}\0".encode())
        with open(path, "rb") as f:
            if size < _FULL_HASH_BELOW:
                h.update(f.read())
                continue
            h.update(f.read(_EDGE_BLOCK))
            for i in range(_SAMPLES):
                f.seek(_EDGE_BLOCK + (size - 2 * _EDGE_BLOCK - _SAMPLE_BLOCK) * i // max(_SAMPLES - 1, 1))
                h.update(f.read(_SAMPLE_BLOCK))
            f.seek(size - _EDGE_BLOCK)
            h.update(f.read(_EDGE_BLOCK))
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()[:20]

