"""One process at a time in a run folder, a results file or a cache being built.

Two trainings resuming in one run folder (say, orphaned ``torchrun`` workers
that outlived a killed launcher, and the resume started after it) overwrite
each other's checkpoints; two evaluations with different setups appending to
one results file mix their records. :class:`FolderLock` is an advisory
``flock`` on a lock file that also records who holds it (pid, host, command,
start time), so the second process is refused with a message naming the
holder, or, for a cache that one process builds and the others reuse, waits
and says for whom.

``flock`` dies with its process: a lock file left by a killed process is not
held, and the next process takes it over (and logs whose it was). The lock
file is opened with ``O_NOFOLLOW``, so a symlink planted at its name is
refused, never truncated through, and with ``O_NONBLOCK``, then checked to be
a regular file: a FIFO planted at its name would otherwise block the read of
the holder's record for ever, and a device would be written into. It is
created with the mode ``open()`` gives (``0o666`` less the umask).

Why not the ``filelock`` package: its Unix lock opens the lock file with
``O_TRUNC`` *before* trying the lock, so every waiting process erases the
holder's record, and it follows a symlink at the lock file's name. Both
defeat what this module is for.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import stat
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["FolderBusyError", "FolderLock", "exclusive", "lock_path_beside"]

log = logging.getLogger(__name__)


class FolderBusyError(RuntimeError):
    """Another live process holds the lock; the message names it."""


def lock_path_beside(target: str | os.PathLike) -> Path:
    """``dir/name`` -> ``dir/.name.lock``: a hidden sidecar, so listings of ``dir`` show only the builds."""
    target = Path(target)
    return target.parent / f".{target.name}.lock"


#: O_NOFOLLOW: a link at the name is refused; O_NONBLOCK: opening a FIFO there returns at once (then refused)
_OPEN_FLAGS = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)


def _refuse_unless_regular(fd: int, path: Path, what: str) -> None:
    """Close ``fd`` and raise :class:`FolderBusyError` unless it is a regular file."""
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else \
            "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file"
        raise FolderBusyError(f"refusing the lock file {path} of the {what}: it is {kind}, not a regular file; "
                              "remove it")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class FolderLock:
    """An exclusive, self-describing lock held for the life of a run.

    Args:
        lock_file: the lock file (created if missing). Use ``run_dir / ".lock"`` for a folder,
            :func:`lock_path_beside` for a file or a folder being built.
        what: what is locked, for messages ("run folder runs/a", "results file out/r.jsonl").

    Examples:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> with FolderLock(run / ".lock", f"run folder {run}") as lock:
        ...     lock.holder()["pid"] == os.getpid()
        True
    """

    def __init__(self, lock_file: str | os.PathLike, what: str | None = None) -> None:
        self.path = Path(lock_file)
        self.what = what or str(self.path)
        self._fd: int | None = None

    # -- holder record ------------------------------------------------------------------------
    def holder(self) -> dict[str, Any] | None:
        """The record written by the process that holds (or last held) the lock, if readable."""
        try:
            fd = os.open(self.path, os.O_RDONLY | _OPEN_FLAGS)
        except OSError:
            return None
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # a FIFO would block the read; nothing to read there
            os.close(fd)
            return None
        try:
            raw = os.read(fd, 4096)
        finally:
            os.close(fd)
        try:
            record = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            return None
        return record if isinstance(record, dict) else None

    def _describe_holder(self) -> str:
        record = self.holder()
        if not record:
            return "another process (no holder record)"
        since = record.get("started")
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, (int, float)) else "?"
        return f"pid {record.get('pid')} on {record.get('host')} ({record.get('command')!s:.120}, since {since})"

    # -- acquire / release ----------------------------------------------------------------------
    def acquire(self, wait: bool = False) -> "FolderLock":
        """Take the lock; refuse (``wait=False``) or wait (``wait=True``) when a live process holds it.

        Raises:
            FolderBusyError: another process holds it and ``wait`` is false.
            OSError: the lock file cannot be created (a read-only folder); the message names it.
        """
        if self._fd is not None:
            return self
        try:
            import fcntl
        except ImportError:  # Windows: no flock; concurrent use stays the user's business there
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | _OPEN_FLAGS, 0o666)  # the umask applies, as for open()
        except OSError as err:
            if self.path.is_symlink():
                raise FolderBusyError(f"refusing the lock file {self.path} of the {self.what}: it is a symlink") from err
            raise OSError(err.errno, f"cannot create the lock file {self.path} of the {self.what}: "
                                     f"{err.strerror or err}") from err
        _refuse_unless_regular(fd, self.path, self.what)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._describe_holder()
                if not wait:
                    raise FolderBusyError(f"the {self.what} is in use by {holder}; wait for it to finish, stop it, "
                                          "or use another folder") from None
                log.warning("waiting for %s, which holds the %s ...", holder, self.what)
                start = time.monotonic()
                fcntl.flock(fd, fcntl.LOCK_EX)
                log.warning("... got the %s after %.0f s", self.what, time.monotonic() - start)
            previous = self.holder()
            if previous and previous.get("pid") != os.getpid() and previous.get("host") == socket.gethostname() \
                    and isinstance(previous.get("pid"), int) and not _pid_alive(previous["pid"]):
                log.info("took over the %s from pid %s, which died without releasing it", self.what, previous["pid"])
            record = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv)[:500],
                      "started": time.time()}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(record).encode("utf-8"), 0)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        """Release the lock (the lock file stays; its record names the last holder)."""
        if self._fd is None:
            return
        import fcntl
        try:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@contextlib.contextmanager
def exclusive(target: str | os.PathLike, what: str = "conversion") -> Iterator[None]:
    """Hold the lock beside ``target`` (``.<name>.lock``) for the block, waiting for another builder.

    For builds that one process does and the others reuse (a dataset conversion, a latent
    cache): the second process waits, then finds the finished build. Look for a finished
    build *before* calling this, so a read-only shared cache is reusable without a lock.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "frames"
        >>> with exclusive(folder):
        ...     folder.mkdir()
        >>> folder.is_dir(), (folder.parent / ".frames.lock").is_file()
        (True, True)
    """
    target = Path(target)
    with FolderLock(lock_path_beside(target), f"{what} {target}").acquire(wait=True):
        yield
