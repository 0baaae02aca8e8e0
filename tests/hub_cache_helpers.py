"""Build a folder in the hub's cache layout, as ``snapshot_download()`` leaves it (no network).

``<cache>/<kind>s--org--name/blobs/<sha256>`` holds each file once;
``snapshots/<rev>/<path>`` is a *relative* symlink to its blob
(``../../blobs/<sha256>``, one more ``../`` per sub-folder); ``refs/main``
holds the revision. The folder name and the links are made with
huggingface_hub's own functions (``repo_folder_name``, ``_create_symlink``:
what ``hf_hub_download`` calls), so the layout is the library's, not our idea of it.
"""
from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path


def as_hub_cache(folder: Path, cache: Path, repo_id: str, *, kind: str = "model",
                 revision: str = "0123456789abcdef0123456789abcdef01234567") -> Path:
    """Lay ``folder``'s files out in ``cache`` as the hub does for ``repo_id``; returns the snapshot folder."""
    from huggingface_hub.file_download import _create_symlink, repo_folder_name

    repo = cache / repo_folder_name(repo_id=repo_id, repo_type=kind)
    snapshot = repo / "snapshots" / revision
    (repo / "blobs").mkdir(parents=True, exist_ok=True)
    for file in sorted(p for p in Path(folder).rglob("*") if p.is_file()):
        blob = repo / "blobs" / hashlib.sha256(file.read_bytes()).hexdigest()
        if not blob.exists():
            shutil.copy2(file, blob)
        link = snapshot / file.relative_to(folder)
        link.parent.mkdir(parents=True, exist_ok=True)
        _create_symlink(str(blob), str(link))  # a relative link, ../../blobs/<sha256>
        assert link.is_symlink() and not os.path.isabs(os.readlink(link)), link
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(revision)
    return snapshot
