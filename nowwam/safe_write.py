"""Writes that a folder someone sent you cannot redirect.

A run folder, a results folder or a cache may come from another user. Writing
into it through a fixed temporary name (``out.tmp``) or a plain ``open(path,
"w")`` follows whatever symlink sits at that name, so a planted
``report.html -> ~/.bashrc`` overwrites a file of yours. Every writer of the
library goes through the functions here instead:

* :func:`atomic_write` writes a unique temporary file created with
  ``O_CREAT | O_EXCL`` (which never follows a link) in the target's folder,
  fsyncs it and renames it over the target; the rename replaces a link, it
  never writes through one. A target that is a symlink resolving outside the
  folder it is written in (or outside ``root``) is refused by name.
* :func:`open_append` opens a log (an evaluation's JSONL records) for appending
  with ``O_NOFOLLOW``: a symlink there is refused instead of followed.
* :func:`resolve_inside` checks that a path read from a folder (an image named
  in a run's index, a checkpoint's shard file) resolves inside it.
* :func:`refuse_folder_link` refuses an output folder that is itself a link
  leading out of its parent (``--out RUN/plots`` with ``plots -> elsewhere``).

Files and folders get the mode ``open()`` and ``mkdir()`` would give them:
``0o666`` / ``0o777`` less the umask (``0o644`` / ``0o755`` under the usual
``022``), so a colleague sharing a cluster folder can read a policy, a
checkpoint or a results file. :func:`tempfile.mkstemp` and
:func:`tempfile.mkdtemp` create ``0600`` / ``0700``, which the rename would
carry to the final name; :func:`create_temp_beside` and
:func:`make_temp_dir_beside` instead create the temporary name with the full
mode and let the kernel apply the umask (and a folder's default ACL) at
creation, exactly as ``open()`` does. The umask is therefore never read: reading
it means ``os.umask(x); os.umask(old)``, which changes it for every thread in
between (a file another thread creates in that window gets the wrong mode) and,
from two threads at once, can leave the wrong umask behind for good.
"""
from __future__ import annotations

import errno
import os
import secrets
from pathlib import Path
from typing import IO

__all__ = [
    "UnsafePathError",
    "atomic_write",
    "create_temp_beside",
    "is_inside",
    "make_temp_dir_beside",
    "open_append",
    "refuse_folder_link",
    "resolve_inside",
]


#: the modes open() and mkdir() create with; the kernel takes the umask (or a default ACL) off them
_FILE_MODE, _DIR_MODE = 0o666, 0o777
_TRIES = 100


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


def refuse_folder_link(folder: str | os.PathLike, what: str = "output folder") -> Path:
    """``folder``, or :class:`UnsafePathError` when it is a symlink leading out of the folder that holds it.

    :func:`atomic_write` keeps a write inside the folder it is written in, but
    when that folder is itself a link (``--out RUN/plots`` with ``plots ->
    ~/elsewhere`` planted in a run someone sent you), "inside" is where the link
    points. Writers given an output folder check it here first; a link within
    the same parent folder is allowed.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "plots").symlink_to("/etc", target_is_directory=True)
        >>> refuse_folder_link(root / "plots")
        Traceback (most recent call last):
        ...
        nowwam.safe_write.UnsafePathError: refusing the output folder ...: it is a symlink to /etc, outside ...
    """
    folder = Path(folder)
    if folder.is_symlink() and not is_inside(folder, folder.parent):
        raise UnsafePathError(f"refusing the {what} {folder}: it is a symlink to {folder.resolve()}, outside "
                              f"{folder.parent}; pass the folder it points to if you mean to write there")
    return folder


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
    fd, tmp = create_temp_beside(path)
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
        fd = os.open(path, flags, _FILE_MODE)  # the umask applies, as for open()
    except OSError as err:
        if path.is_symlink():
            raise UnsafePathError(f"refusing to append to {path}: it is a symlink (to {path.resolve()})") from err
        raise OSError(err.errno, f"could not open {path} for appending: {err.strerror or err}") from err
    return os.fdopen(fd, "a", encoding=encoding)


def _temp_name(path: Path, suffix: str = ".tmp") -> Path:
    # ``.<name>.<random>.tmp``: hidden, and the shape ``clean_stale_temp_files`` and merges look for
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}{suffix}")


def _no_free_name(path: Path) -> FileExistsError:
    return FileExistsError(errno.EEXIST, f"no free temporary name beside {path} after {_TRIES} tries")


def create_temp_beside(path: str | os.PathLike) -> tuple[int, Path]:
    """Create a new, unique, hidden ``.<name>.<random>.tmp`` file beside ``path``; ``(fd, temp path)``.

    The file is created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (a name that
    exists, a planted link included, is never reused or followed) and the mode
    ``open()`` would give it (``0o666`` less the umask), so renaming it over
    ``path`` gives a file as readable as one written with ``open()``.

    Examples:
        >>> import tempfile
        >>> fd, tmp = create_temp_beside(Path(tempfile.mkdtemp()) / "a.json")
        >>> os.close(fd); tmp.name.startswith(".a.json.") and tmp.name.endswith(".tmp")
        True
    """
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) \
        | getattr(os, "O_BINARY", 0)
    for _ in range(_TRIES):
        tmp = _temp_name(path)
        try:
            return os.open(tmp, flags, _FILE_MODE), tmp  # the umask applies here, as for open()
        except FileExistsError:
            continue
    raise _no_free_name(path)


def make_temp_dir_beside(path: str | os.PathLike, suffix: str = ".tmp") -> Path:
    """Create a new, unique, hidden ``.<name>.<random><suffix>`` folder beside ``path``.

    For a folder written whole and renamed into place (a sharded checkpoint):
    created with the mode ``mkdir()`` gives (``0o777`` less the umask), not
    :func:`tempfile.mkdtemp`'s ``0700``, which the rename would keep.

    Examples:
        >>> import tempfile
        >>> tmp = make_temp_dir_beside(Path(tempfile.mkdtemp()) / "step_1.dcp")
        >>> tmp.is_dir(), tmp.name.startswith(".step_1.dcp.")
        (True, True)
    """
    path = Path(path)
    for _ in range(_TRIES):
        tmp = _temp_name(path, suffix)
        try:
            os.mkdir(tmp, _DIR_MODE)  # never follows a link at its name (an existing name fails); umask applies
            return tmp
        except FileExistsError:
            continue
    raise _no_free_name(path)


def _unlink_quietly(path: str | Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
