"""One builder at a time for an on-disk conversion or cache.

Two processes can ask for the same conversion at once: the ranks of a
``torchrun`` job before the process group exists, or two runs of one user
sharing ``~/.cache/nowwam``. Without a lock both build into the same
temporary folder and one rename fails (or, worse, one reads the other's
half-written frames). :func:`exclusive` serialises them with an advisory
``flock`` on a sidecar file: the second waits, then finds the finished
conversion and reuses it. The lock dies with its process, so a killed
builder never leaves a stale lock behind.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = ["exclusive"]


@contextlib.contextmanager
def exclusive(target: str | os.PathLike, what: str = "conversion") -> Iterator[None]:
    """Hold an exclusive lock on ``.<target>.lock`` (beside ``target``) for the duration of the block.

    Args:
        target: the folder being built (the lock file sits beside it).
        what: named in the message printed while waiting for another process.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "frames"
        >>> with exclusive(folder):
        ...     folder.mkdir()
        >>> folder.is_dir(), (folder.parent / ".frames.lock").is_file()
        (True, True)
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    lock_path = target.parent / f".{target.name}.lock"  # hidden: listings of the parent show only the builds
    try:
        import fcntl
    except ImportError:  # Windows: no flock; concurrent builds stay the user's business there
        yield
        return
    with open(lock_path, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"[nowwam] waiting for another process building the {what} {target} ...", file=sys.stderr, flush=True)
            start = time.monotonic()
            fcntl.flock(handle, fcntl.LOCK_EX)
            print(f"[nowwam] ... done after {time.monotonic() - start:.0f} s", file=sys.stderr, flush=True)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
