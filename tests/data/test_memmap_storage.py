"""Opening a latent cache or a converted dataset someone else wrote never unpickles (issue 21.1).

tensordict's ``load_memmap`` unpickles a non-tensor entry's ``other.pickle`` by
default. Each test plants such an entry, whose unpickling would create a
marker file, in a folder that is otherwise complete and valid (every recorded
``.memmap`` file keeps its size), and opens it the way a training does.
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import NonTensorData, TensorDict

from nowwam.data import CacheMismatchError, DatasetMismatchError, FrameDataset, LatentCache, build_cache
from nowwam.data import build_frame_dataset
from nowwam.data import memmap_storage


class _Payload:
    """Unpickling this creates ``marker``: proof that the loader ran code from the folder."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _plant_pickle(folder: Path, marker: Path) -> Path:
    """Rewrite the memmapped TensorDict at ``folder`` with an extra non-tensor entry whose pickle runs code."""
    data = TensorDict.load_memmap(folder, allow_pickle=False).to_tensordict()
    data["note"] = NonTensorData({1, 2}, batch_size=data.batch_size)  # a set: not JSON, so pickled
    sizes = {p.relative_to(folder): p.stat().st_size for p in folder.rglob("*.memmap")}
    shutil.rmtree(folder)
    data.memmap(folder)
    assert {p.relative_to(folder): p.stat().st_size for p in folder.rglob("*.memmap")} == sizes
    pickles = list(folder.rglob("other.pickle"))
    assert len(pickles) == 1, pickles
    pickles[0].write_bytes(pickle.dumps(_Payload(marker)))
    return pickles[0]


def _cache(root: Path, **kw) -> LatentCache:
    return build_cache(root, torch.arange(12.0).reshape(6, 2), lambda x: x * 2, cache_id="double",
                       dataset_fingerprint="toy", batch_size=4, progress=False, **kw)


def _dataset(out: Path) -> FrameDataset:
    ep = {"action": torch.randn(5, 2), ("observation", "state"): torch.randn(5, 3)}
    return build_frame_dataset([(ep, 0), (ep, 0)], total_frames=10, out_dir=out, tasks=["pick"], fingerprint="x",
                               chunk_size=4)


def test_the_planted_pickle_would_run_code_with_tensordicts_default(tmp_path):
    """The reproduction: what the readers called before loads the planted entry and runs it."""
    ds = _dataset(tmp_path / "ds")
    marker = tmp_path / "PWNED"
    _plant_pickle(ds.path / "frames", marker)
    with pytest.warns(FutureWarning):
        try:
            TensorDict.load_memmap(ds.path / "frames")
        except Exception:  # the payload returns a file object, which tensordict then chokes on
            pass
    assert marker.exists()


def test_a_latent_cache_with_a_pickled_entry_is_refused_without_running_it(tmp_path):
    cache = _cache(tmp_path)
    marker = tmp_path / "PWNED"
    planted = _plant_pickle(cache.path / "data", marker)
    with pytest.raises(CacheMismatchError, match="other.pickle") as err:
        LatentCache(cache.path)
    assert str(planted) in str(err.value)
    assert not marker.exists()


def test_build_cache_reuse_refuses_a_pickled_entry(tmp_path):
    cache = _cache(tmp_path)
    marker = tmp_path / "PWNED"
    _plant_pickle(cache.path / "data", marker)
    with pytest.raises(CacheMismatchError, match="pickle"):
        _cache(tmp_path)
    assert not marker.exists()


def test_build_cache_resume_refuses_a_pickled_entry(tmp_path):
    """An unfinished cache is reopened to resume it: that load must not unpickle either."""
    cache = _cache(tmp_path)
    (cache.path / "progress.json").write_text(json.dumps({"done": 4}))
    meta = json.loads((cache.path / "cache_meta.json").read_text())
    meta.pop("files")
    (cache.path / "cache_meta.json").write_text(json.dumps(meta))
    marker = tmp_path / "PWNED"
    _plant_pickle(cache.path / "data", marker)
    with pytest.raises(CacheMismatchError, match="pickle"):
        _cache(tmp_path)
    assert not marker.exists()


def test_a_converted_dataset_with_a_pickled_entry_is_refused_without_running_it(tmp_path):
    ds = _dataset(tmp_path / "ds")
    marker = tmp_path / "PWNED"
    planted = _plant_pickle(ds.path / "frames", marker)
    with pytest.raises(DatasetMismatchError, match="other.pickle") as err:
        FrameDataset(ds.path)
    assert str(planted) in str(err.value)
    with pytest.raises(DatasetMismatchError, match="pickle"):
        FrameDataset.check_existing(ds.path, ds.fingerprint)  # the readers' reuse path
    assert not marker.exists()


def test_a_pickle_under_another_name_is_refused_too(tmp_path):
    """Only ``.memmap`` arrays and ``meta.json`` belong in the folder; anything else is named and refused."""
    ds = _dataset(tmp_path / "ds")
    (ds.path / "frames" / "observation" / "extra.bin").write_bytes(b"\x80\x04N.")
    with pytest.raises(DatasetMismatchError, match="extra.bin"):
        FrameDataset(ds.path)


def test_load_memmap_checked_opens_a_plain_folder(tmp_path):
    TensorDict({"a": torch.arange(3), ("b", "c"): torch.zeros(3, 2)}, [3]).memmap(tmp_path / "td")
    td = memmap_storage.load_memmap_checked(tmp_path / "td", "toy")
    assert td["a"].tolist() == [0, 1, 2] and td["b", "c"].shape == (3, 2)


@pytest.mark.skipif(os.name != "posix", reason="symlinks")
def test_a_symlinked_entry_is_refused(tmp_path):
    """A data file that is a link can point anywhere: the folder must hold its own files."""
    ds = _dataset(tmp_path / "ds")
    victim = next((ds.path / "frames").rglob("*.memmap"))
    outside = tmp_path / "elsewhere.memmap"
    shutil.copy(victim, outside)
    victim.unlink()
    victim.symlink_to(outside)
    with pytest.raises(DatasetMismatchError, match="symlink"):
        FrameDataset(ds.path)


def test_an_array_declared_larger_than_its_file_is_refused_before_mapping(tmp_path):
    """tensordict maps a ``.memmap`` file with the shape its ``meta.json`` declares (and zero-extends it)."""
    ds = _dataset(tmp_path / "ds")
    meta_path = ds.path / "frames" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["action"]["shape"] = [10, 1 << 40]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetMismatchError, match="declares 'action'"):
        FrameDataset(ds.path)
