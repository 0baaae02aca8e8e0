"""The one rule for links in a folder read from disk, the hub's cache included.

``snapshot_download()`` (without ``local_dir``) lays a repository out as::

    <cache>/models--org--name/          # or datasets--org--name, spaces--org--name
        blobs/<sha256>                  # the files
        refs/main                       # the commit the branch points to
        snapshots/<commit>/config.json -> ../../blobs/<sha256>   # relative links

so every file of a snapshot folder resolves *outside* that folder. A loader
that refuses links leaving the folder it reads refuses the whole cache; one
that follows every link reads whatever a planted link points to. The rule,
for a policy folder and a dataset alike:

* a path is taken inside the folder as written (no ``..`` out of it);
* followed through its links, it must resolve inside :func:`link_root` of the
  folder: the cache root (the folder holding ``models--org--name``,
  ``datasets--org--name``, ...) when the folder lies in a snapshot of the
  hub's cache, the folder itself otherwise.

The cache root is the bound, as huggingface_hub's own cache tools see a cache:
one folder of repositories whose snapshots link into their blobs. Nothing that
a link in a snapshot names may lie outside it.
"""
from __future__ import annotations

import os
from pathlib import Path

from nowwam.safe_write import UnsafePathError, is_inside

__all__ = ["HUB_REPO_KINDS", "hub_repository", "link_root", "resolve_link", "check_links"]

#: the repository kinds of the hub's cache (``<kind>--<org>--<name>`` folders)
HUB_REPO_KINDS = ("models", "datasets", "spaces")


def _absolute(path: str | os.PathLike) -> Path:
    """``path`` made absolute against the working directory, ``..`` collapsed, links *not* followed."""
    return Path(os.path.normpath(os.path.abspath(os.path.expanduser(os.fspath(path)))))


def hub_repository(folder: str | os.PathLike) -> Path | None:
    """The ``<kind>--org--name`` folder when ``folder`` lies in one of its ``snapshots/<rev>/``; else None.

    Read from the path as written (links not followed): the snapshot folder
    is what the caller chose to read. The innermost match wins (the tighter bound).

    Examples:
        >>> hub_repository("/c/hub/models--org--name/snapshots/0a1b/vae")
        PosixPath('/c/hub/models--org--name')
        >>> hub_repository("/c/hub/datasets--org--toy/snapshots/0a1b")
        PosixPath('/c/hub/datasets--org--toy')
        >>> hub_repository("/c/hub/models--org--name/blobs") is None, hub_repository("/data/policy") is None
        (True, True)
    """
    parts = _absolute(folder).parts
    for i in range(len(parts) - 3, 0, -1):
        kind, sep, rest = parts[i].partition("--")
        if kind in HUB_REPO_KINDS and sep and rest and parts[i + 1] == "snapshots":
            return Path(*parts[: i + 1])
    return None


def link_root(folder: str | os.PathLike) -> Path:
    """Where links read from ``folder`` may resolve: the cache root holding its hub repository, or the folder itself.

    Examples:
        >>> link_root("/c/hub/models--org--name/snapshots/0a1b"), link_root("/data/policy")
        (PosixPath('/c/hub'), PosixPath('/data/policy'))
    """
    repo = hub_repository(folder)
    return repo.parent if repo is not None else _absolute(folder)


def resolve_link(path: str | os.PathLike, folder: str | os.PathLike, what: str = "file") -> Path:
    """``path`` resolved, or :class:`~nowwam.safe_write.UnsafePathError` when it breaks the rule above.

    Args:
        path: the path to check; a relative one is taken relative to ``folder``.
        folder: the folder being read (a policy folder, a dataset root, a hub snapshot).
        what: named in the error.

    Examples:
        >>> import tempfile
        >>> repo = Path(tempfile.mkdtemp()) / "models--org--name"
        >>> (repo / "blobs").mkdir(parents=True)
        >>> _ = (repo / "blobs" / "abc").write_text("{}")
        >>> snap = repo / "snapshots" / "0a1b"
        >>> snap.mkdir(parents=True)
        >>> (snap / "config.json").symlink_to("../../blobs/abc")
        >>> resolve_link("config.json", snap) == (repo / "blobs" / "abc").resolve()
        True
        >>> (snap / "evil.json").symlink_to("/etc/hostname")
        >>> resolve_link("evil.json", snap)
        Traceback (most recent call last):
        ...
        nowwam.safe_write.UnsafePathError: file ... resolves outside the hub cache root ...
    """
    base = _absolute(folder)
    path = Path(os.path.expanduser(os.fspath(path)))
    written = _absolute(path if path.is_absolute() else base / path)
    if not (written == base or base in written.parents):
        raise UnsafePathError(f"{what} {written} is not inside {base}; a folder you read may not name files "
                              "elsewhere")
    root = link_root(base)
    if not is_inside(written, root):
        where = (f"the hub cache root {root} holding {base}" if root != base else f"{base}")
        raise UnsafePathError(f"{what} {written} resolves outside {where} (to {written.resolve()}); a link may "
                              "not point at files elsewhere")
    return written.resolve()


def check_links(folder: str | os.PathLike, what: str = "file") -> None:
    """Every entry under ``folder``, through linked folders too, obeys :func:`resolve_link`.

    A linked folder that stays inside :func:`link_root` is walked as well (once:
    a link cycle ends the walk), so a link inside it cannot lead out either.

    Raises:
        UnsafePathError: naming the first entry that resolves outside :func:`link_root`.
    """
    base = _absolute(folder)
    pending, seen = [base], set()
    while pending:
        top = pending.pop()
        real = top.resolve()
        if real in seen or not top.is_dir():
            continue
        seen.add(real)
        for entry in sorted(top.iterdir()):
            if entry.is_symlink():
                resolve_link(entry, base, what)
            if entry.is_dir():
                pending.append(entry)
