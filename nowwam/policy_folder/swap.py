"""A folder written whole or not at all: build it beside the target, then swap the two.

``save_pretrained`` over an existing policy folder used to write its files one
by one; a process killed between two of them left new weights beside the old
normaliser and config, which loaded as a policy that never existed. Here every
file is written into a hidden sibling (``.<name>.<random>.saving``, same file
system), and only a complete folder is put in place:

* the target does not exist: one ``rename``;
* it exists: ``renameat2(RENAME_EXCHANGE)`` swaps the two folders in one
  atomic step (Linux); where that call is missing, the old folder is renamed
  aside and the new one renamed in (a crash between the two leaves the name
  absent, never a mix).

Entries of the old folder that the new save does not own (a user's notes, a
``.git``) are moved into the new one; the rest of the old folder is deleted.
A crash before the swap leaves the old folder untouched and a hidden
``.saving`` sibling, which the next save of the same target removes.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shutil
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path

from nowwam.folder_lock import exclusive
from nowwam.safe_write import make_temp_dir_beside

__all__ = ["swapped_in_folder"]

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` atomically; False where the system cannot (then nothing was changed)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):  # not Linux, or a libc without renameat2 (glibc < 2.28)
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):  # a file system without the exchange
        return False
    raise OSError(code, f"could not swap {a} and {b}: {os.strerror(code)}")


def _is_staging_of(name: str, target: str) -> bool:
    """Whether ``name`` is a staging folder :func:`~nowwam.safe_write.make_temp_dir_beside` made for ``target`` here."""
    prefix, suffix = f".{target}.", ".saving"
    middle = name[len(prefix):-len(suffix)]
    return name.startswith(prefix) and name.endswith(suffix) and len(middle) == 8 and "." not in middle


@contextmanager
def swapped_in_folder(target: str | os.PathLike, owned: Collection[str]) -> Iterator[Path]:
    """Yield an empty staging folder; on a clean exit it replaces ``target`` whole.

    Args:
        target: the folder to (re)write; a symlink to a folder is followed (the
            user named it), the swap happens where it points.
        owned: the top-level names a save writes; the old folder's other entries
            are kept (moved into the new folder).

    Raises:
        NotADirectoryError: ``target`` exists and is not a folder.

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "policy"
        >>> for text in ("old", "new"):
        ...     with swapped_in_folder(out, owned={"a.txt"}) as stage:
        ...         _ = (stage / "a.txt").write_text(text)
        >>> (out / "a.txt").read_text(), sorted(p.name for p in out.parent.iterdir())  # the lock of the saves
        ('new', ['.policy.lock', 'policy'])
    """
    target = Path(os.path.abspath(target))
    if target.is_symlink():
        target = target.resolve()
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"{target} exists and is not a folder; a policy folder cannot be saved there")
    target.parent.mkdir(parents=True, exist_ok=True)
    # one save of this folder at a time: the sweep below would otherwise delete another save's staging folder
    with exclusive(target, "policy folder save"):
        for stale in target.parent.iterdir():  # left by a save killed before its swap (names compared, no glob)
            if _is_staging_of(stale.name, target.name) and stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale, ignore_errors=True)
        # the mode mkdir() gives (the umask applies), not mkdtemp's private 0700: a policy folder is shared
        stage = make_temp_dir_beside(target, suffix=".saving")
        trash = stage  # the folder the old policy ends in (after an exchange: the staging folder itself)
        old_is_lost = False  # the old folder could not be put back: its copy in `trash` is all there is
        try:
            yield stage
            if not target.exists():
                os.rename(stage, target)
                return
            if _exchange(stage, target):
                old = stage
            else:
                trash = make_temp_dir_beside(target, suffix=".saving")
                old = trash / "old"
                os.rename(target, old)
                try:
                    os.rename(stage, target)
                except BaseException:
                    try:
                        os.rename(old, target)  # put the old folder back rather than leave the name empty
                    except OSError:
                        old_is_lost = True
                    raise
            # `old` holds the previous folder: keep the entries the save does not own, drop the rest
            for entry in old.iterdir():
                if entry.name not in owned and not (target / entry.name).exists() and not entry.name.endswith(".tmp"):
                    os.rename(entry, target / entry.name)
        finally:  # `stage` is gone once renamed into place; what is left at these names is not needed
            shutil.rmtree(stage, ignore_errors=True)
            if trash != stage and not old_is_lost:
                shutil.rmtree(trash, ignore_errors=True)
