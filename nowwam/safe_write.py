"""Writes that a folder someone sent you cannot redirect.

A run folder, a results folder or a cache may come from another user. Writing
into it through a fixed temporary name (``out.tmp``) or a plain ``open(path,
"w")`` follows whatever symlink sits at that name, so a planted
``report.html -> ~/.bashrc`` overwrites a file of yours. Every writer of the
library goes through the three functions here instead:

* :func:`atomic_write` writes a unique temporary file created with
  ``O_CREAT | O_EXCL`` (which never follows a link) in the target's folder,
  fsyncs it and renames it over the target; the rename replaces a link, it
  never writes through one. A target that is a symlink resolving outside the
  folder it is written in (or outside ``root``) is refused by name.
* :func:`open_append` opens a log (an evaluation's JSONL records) for appending
  with ``O_NOFOLLOW``: a symlink there is refused instead of followed.
* :func:`resolve_inside` checks that a path read from a folder (an image named
  in a run's index, a checkpoint's shard file) resolves inside it.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import IO

__all__ = ["UnsafePathError", "atomic_write", "open_append", "resolve_inside", "is_inside"]


class UnsafePathError(OSError):
    """A path that would read or write outside the folder it belongs to (a planted symlink, ``..``)."""


def is_inside(path: str | os.PathLike, root: str | os.PathLike) -> bool:
    """Whether ``path`` resolves (symlinks followed) to ``root`` or below it.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> is_inside(root / "a" / "b.txt", root), is_inside(root / ".." / "x", root)
        (True, False)
    """
    resolved, base = Path(path).resolve(), Path(root).resolve()
    return resolved == base or base in resolved.parents


def resolve_inside(path: str | os.PathLike, root: str | os.PathLike, what: str = "file") -> Path:
    """``path`` resolved, or :class:`UnsafePathError` when it leaves ``root``.

    Args:
        path: the path to check (relative paths are taken relative to ``root``).
        root: the folder it must stay in.
        what: named in the error.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> resolve_inside("plots/a.png", root) == (root / "plots" / "a.png").resolve()
        True
        >>> resolve_inside("../../etc/passwd", root)
        Traceback (most recent call last):
        ...
        nowwam.safe_write.UnsafePathError: ... resolves outside ...
    """
    path = Path(path)
    if not path.is_absolute():
        path = Path(root) / path
    if not is_inside(path, root):
        raise UnsafePathError(f"{what} {path} resolves outside {Path(root)} (to {path.resolve()}); "
                              "a folder you were sent may not point at files elsewhere")
    return path.resolve()


def _check_target(path: Path, root: str | os.PathLike | None) -> None:
    if path.is_symlink():
        base = Path(root) if root is not None else path.parent
        if not is_inside(path, base):
            raise UnsafePathError(f"refusing to write {path}: it is a symlink to {path.resolve()}, outside {base}")
    if root is not None and not is_inside(path.parent, root):
        raise UnsafePathError(f"refusing to write {path}: its folder resolves outside {Path(root)}")


def atomic_write(path: str | os.PathLike, data: bytes | str, *, root: str | os.PathLike | None = None,
                 encoding: str = "utf-8") -> Path:
    """Write ``data`` to ``path`` atomically, never through a symlink.

    A crash at any point leaves the old file or the new one, never half of one;
    the only leftover is a hidden ``.<name>.<random>.tmp`` beside it.

    Args:
        path: the file to write (its folder is created).
        data: bytes, or text encoded with ``encoding``.
        root: the folder the write must stay in (default: the target's own folder).
        encoding: for text data.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        UnsafePathError: ``path`` is a symlink resolving outside ``root`` (or its folder).
        OSError: the write failed (a full disk, a read-only folder); the message names ``path``.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> atomic_write(root / "table.md", "| a |\\n").read_text()
        '| a |\\n'
        >>> (root / "report.html").symlink_to("/etc/hostname")
        >>> atomic_write(root / "report.html", "<html>")
        Traceback (most recent call last):
        ...
        nowwam.safe_write.UnsafePathError: refusing to write ...: it is a symlink to ..., outside ...
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_target(path, root)
    payload = data.encode(encoding) if isinstance(data, str) else bytes(data)
    # mkstemp opens with O_CREAT | O_EXCL: a name that exists (a planted link included) is never reused.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as stream:
            stream.write(payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)  # replaces a link at `path` itself, never the file it points to
    except OSError as err:
        _unlink_quietly(tmp)
        if isinstance(err, UnsafePathError):
            raise
        raise OSError(err.errno, f"could not write {path}: {err.strerror or err}") from err
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return path


def open_append(path: str | os.PathLike, encoding: str = "utf-8") -> IO[str]:
    """Open ``path`` for appending text, refusing a symlink instead of following it.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "records.jsonl"
        >>> with open_append(path) as stream:
        ...     _ = stream.write("{}\\n")
        >>> path.read_text()
        '{}\\n'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as err:
        if path.is_symlink():
            raise UnsafePathError(f"refusing to append to {path}: it is a symlink (to {path.resolve()})") from err
        raise OSError(err.errno, f"could not open {path} for appending: {err.strerror or err}") from err
    return os.fdopen(fd, "a", encoding=encoding)


def _unlink_quietly(path: str | Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
