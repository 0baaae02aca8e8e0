"""Datasets as ``snapshot_download()`` leaves them in the hub's cache: every file a symlink into ``blobs/`` (issue 23.4).

The layout is fabricated: a LeRobot dataset is written, then every file is
moved to ``blobs/<sha256>`` and replaced by the relative link the hub writes
(``snapshots/<rev>/meta/info.json -> ../../../blobs/<sha256>``).
"""
from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest
import torch

from data_helpers import write_lerobot
from nowwam.data import DatasetMismatchError, files_fingerprint, load_lerobot


def _as_hub_cache(dataset: Path, cache: Path, revision: str = "0123abcd") -> Path:
    repo = cache / "datasets--someone--toy"
    snapshot = repo / "snapshots" / revision
    (repo / "blobs").mkdir(parents=True)
    for file in sorted(p for p in dataset.rglob("*") if p.is_file()):
        rel = file.relative_to(dataset)
        digest = hashlib.sha256(file.read_bytes()).hexdigest()
        blob = repo / "blobs" / digest
        if not blob.exists():
            shutil.copy2(file, blob)
        link = snapshot / rel
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(blob, link.parent))
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(revision)
    return snapshot


@pytest.fixture
def snapshot(tmp_path, episodes):
    return _as_hub_cache(write_lerobot(tmp_path / "plain", episodes), tmp_path / "hub")


def test_a_dataset_in_the_hub_cache_layout_loads(tmp_path, snapshot):
    assert (snapshot / "meta" / "info.json").is_symlink()
    hub = load_lerobot(snapshot, tmp_path / "from_hub", progress=False)
    plain = load_lerobot(tmp_path / "plain", tmp_path / "from_plain", progress=False)
    assert len(hub) == len(plain) == 43
    for key in plain.data.keys(True, True):
        assert torch.equal(hub.data[key], plain.data[key]), key


def test_the_fingerprint_follows_the_links_to_the_blobs(tmp_path, snapshot):
    files = sorted(p for p in snapshot.rglob("*") if p.is_symlink())
    before = files_fingerprint(snapshot, files)
    assert files_fingerprint(snapshot, [os.path.relpath(p, snapshot) for p in files]) == before
    blob = (snapshot / "meta" / "info.json").resolve()
    text = blob.read_text()
    blob.write_text(text + " ")  # an edit of the blob the link points to
    assert files_fingerprint(snapshot, files) != before


def test_a_new_revision_of_the_dataset_is_not_served_from_the_old_conversion(tmp_path, snapshot):
    load_lerobot(snapshot, tmp_path / "out", progress=False)
    parquet = next((snapshot / "data").rglob("*.parquet"))
    blob = parquet.resolve()
    new_blob = blob.with_name(blob.name + "-v2")
    shutil.copy(blob, new_blob)
    with open(new_blob, "ab") as f:
        f.write(b"\0")  # another blob, as a new revision brings
    parquet.unlink()
    parquet.symlink_to(os.path.relpath(new_blob, parquet.parent))
    with pytest.raises(DatasetMismatchError, match="fingerprint"):
        load_lerobot(snapshot, tmp_path / "out", progress=False)


def test_files_outside_the_root_are_still_refused(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    (tmp_path / "other.txt").write_text("x")
    with pytest.raises(ValueError, match="not under the dataset root"):
        files_fingerprint(root, [tmp_path / "other.txt"])


def test_a_dataset_laid_out_by_huggingface_hub_loads(tmp_path, episodes):
    """The layout made with huggingface_hub's own functions (repo folder name, relative links)."""
    from tests.hub_cache_helpers import as_hub_cache

    plain = write_lerobot(tmp_path / "plain", episodes)
    snapshot = as_hub_cache(plain, tmp_path / "hub", "someone/toy", kind="dataset")
    assert snapshot.parts[-3] == "datasets--someone--toy"
    assert len(load_lerobot(snapshot, tmp_path / "out", progress=False)) == 43


@pytest.mark.parametrize("relative", [True, False])
def test_a_link_leaving_the_cache_root_is_refused_before_anything_is_read(tmp_path, snapshot, relative):
    """The one link rule of policy folders and datasets (nowwam.hub_cache): inside the cache root, never out."""
    from nowwam.safe_write import UnsafePathError

    tasks = next(p for p in (snapshot / "meta").iterdir() if p.name.startswith("tasks"))
    planted = tmp_path / f"planted{tasks.suffix}"  # beside the cache root (tmp_path / "hub")
    planted.write_bytes(tasks.read_bytes())  # readable: only the rule can stop it
    tasks.unlink()
    tasks.symlink_to(os.path.relpath(planted, tasks.parent) if relative else planted)
    with pytest.raises(UnsafePathError, match=f"{tasks.name} resolves outside the hub cache root"):
        load_lerobot(snapshot, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_link_to_another_place_inside_the_cache_root_is_followed(tmp_path, snapshot):
    tasks = next(p for p in (snapshot / "meta").iterdir() if p.name.startswith("tasks"))
    planted = tmp_path / "hub" / f"shared{tasks.suffix}"  # in the cache root, outside the repository
    planted.write_bytes(tasks.read_bytes())
    tasks.unlink()
    tasks.symlink_to(os.path.relpath(planted, tasks.parent))
    assert len(load_lerobot(snapshot, tmp_path / "out", progress=False)) == 43