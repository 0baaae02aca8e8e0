"""Edge cases of the readers found in the held-out check (issue 9, item 4).

Each test reproduces a case that failed (or passed silently with wrong data)
before the fix; the comment above each says what used to happen.
"""
from __future__ import annotations

import io
import json
import os

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from data_helpers import make_demo, make_episode, write_lerobot, write_libero_hdf5
from nowwam.data import DatasetMismatchError, LeRobotFormatError, files_fingerprint, load_lerobot, load_libero_hdf5
from nowwam.data.fingerprint import _EDGE_BLOCK, _SAMPLE_BLOCK, _SAMPLES
from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY


def _parquet(root, e):
    return root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"


def _set_length(root, e, length):
    path = root / "meta" / "episodes.jsonl"
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    rows[e]["length"] = length
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


# -- relative roots, errors naming the right episode / file / demo -------------------------------
def test_relative_root(tmp_path, episodes, monkeypatch):
    # used to fail with FileNotFoundError (root prefix doubled: src/src/meta/info.json)
    write_lerobot(tmp_path / "src", episodes)
    monkeypatch.chdir(tmp_path)
    ds = load_lerobot("src", "out", progress=False)
    assert torch.equal(ds.episode(3)[ACTION_KEY], episodes[3][0]["actions"])


def test_nan_error_names_the_loaded_episode(tmp_path, episodes):
    # used to say "episode 0" for the only episode loaded, whatever its index
    root = write_lerobot(tmp_path / "src", episodes)
    table = pq.read_table(_parquet(root, 2))
    col = table.column_names.index("actions")
    pq.write_table(table.set_column(col, "actions", pa.array([[float("nan")] * 7])), _parquet(root, 2))
    with pytest.raises(ValueError, match=r"episode 2 \(data/chunk-000/episode_000002.parquet\), key 'action' contains NaN"):
        load_lerobot(root, tmp_path / "out", episodes=[2], progress=False)


def test_hdf5_errors_name_file_and_demo(tmp_path):
    # used to say "LIBERO HDF5 (1 files): episode 1" with no file or demo
    demos = [make_demo(3, 0), dict(make_demo(3, 1), actions=np.full((3, 7), np.nan))]
    path = write_libero_hdf5(tmp_path / "nan_demo.hdf5", "x", demos)
    with pytest.raises(ValueError, match=r"nan_demo.hdf5:data/demo_1, key 'action' contains NaN"):
        load_libero_hdf5(path, tmp_path / "out", progress=False)
    empty = write_libero_hdf5(tmp_path / "empty_demo.hdf5", "x", [make_demo(2, 0), {k: v[:0] for k, v in make_demo(2, 1).items()}])
    with pytest.raises(ValueError, match=r"empty_demo.hdf5:data/demo_1 is empty"):
        load_libero_hdf5(empty, tmp_path / "out2", progress=False)


# -- empty episodes and mis-sized frames --------------------------------------------------------
def test_empty_episode_named(tmp_path, episodes):
    # used to fail inside numpy ("need at least one array to stack"), naming no file
    root = write_lerobot(tmp_path / "src", episodes)
    table = pq.read_table(_parquet(root, 1))
    pq.write_table(table.slice(0, 0), _parquet(root, 1))
    _set_length(root, 1, 0)
    with pytest.raises(LeRobotFormatError, match=r"episode 1 \(data/chunk-000/episode_000001.parquet\) is empty"):
        load_lerobot(root, tmp_path / "out", progress=False)


def test_mis_sized_frame_named(tmp_path, episodes):
    # used to fail inside numpy ("all input arrays must have the same shape"), naming no file
    root = write_lerobot(tmp_path / "src", episodes)
    table = pq.read_table(_parquet(root, 0))
    cells = table.column("image").to_pylist()
    buf = io.BytesIO()
    Image.fromarray(np.zeros((12, 16, 3), np.uint8)).save(buf, format="PNG")
    cells[7] = {"bytes": buf.getvalue(), "path": None}
    table = table.set_column(table.column_names.index("image"), "image", pa.array(cells, type=table.schema.field("image").type))
    pq.write_table(table, _parquet(root, 0))
    with pytest.raises(LeRobotFormatError, match=r"'image' at episode 0 \(data/chunk-000/episode_000000.parquet\) row 7"):
        load_lerobot(root, tmp_path / "out", progress=False)


# -- staleness -----------------------------------------------------------------------------------
def test_same_size_edit_of_a_large_source_is_detected(tmp_path):
    # a >= 1 MiB file edited in place with the same size used to keep its fingerprint: the stale conversion was served
    demo = make_demo(60, 0, size=64)
    path = write_libero_hdf5(tmp_path / "big_demo.hdf5", "x", [demo])
    assert path.stat().st_size >= 1 << 20
    ds = load_libero_hdf5(path, tmp_path / "out", progress=False)
    assert torch.equal(ds.data[ACTION_KEY], torch.from_numpy(demo["actions"].astype(np.float32)))
    del ds
    size = path.stat().st_size
    with h5py.File(path, "r+") as f:  # a pixel in the middle of the file, far from its first and last 64 KiB
        f["data/demo_0/obs/agentview_rgb"][30, 10, 10] = 255 - demo["agentview_rgb"][30, 10, 10]
    assert path.stat().st_size == size
    with pytest.raises(DatasetMismatchError, match="source files or the read options changed"):
        load_libero_hdf5(path, tmp_path / "out", progress=False)
    ds = load_libero_hdf5(path, tmp_path / "out", overwrite=True, progress=False)
    # rotated by 180 degrees: (10, 10) of 64 x 64 lands at (53, 53)
    assert ds.data[IMAGE_KEY][30, :, 53, 53].tolist() == (255 - demo["agentview_rgb"][30, 10, 10]).tolist()


def test_fingerprint_samples_inside_large_files(tmp_path):
    # even with the modification time put back, a same-size edit at a sampled block changes the fingerprint
    path = tmp_path / "payload.bin"
    path.write_bytes(bytes(3 << 20))
    before = files_fingerprint(tmp_path, [path])
    st = path.stat()
    size = st.st_size
    with open(path, "r+b") as f:
        f.seek(_EDGE_BLOCK + (size - 2 * _EDGE_BLOCK - _SAMPLE_BLOCK) * (_SAMPLES // 2) // (_SAMPLES - 1))
        f.write(b"\x01")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert files_fingerprint(tmp_path, [path]) != before
    # an edit between the sampled blocks is caught by the modification time
    between = files_fingerprint(tmp_path, [path])
    with open(path, "r+b") as f:
        f.seek(_EDGE_BLOCK + _SAMPLE_BLOCK + 100)  # between the first and the second sampled block
        f.write(b"\x02")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert files_fingerprint(tmp_path, [path]) != between


# -- HDF5 images that are not uint8 ---------------------------------------------------------------
def test_non_uint8_hdf5_images(tmp_path):
    # used to be stored [N, H, W, 3] and unrotated, with no error
    demo = make_demo(3, 0)
    demo["agentview_rgb"] = demo["agentview_rgb"].astype(np.uint16)
    path = write_libero_hdf5(tmp_path / "u16_demo.hdf5", "x", [demo])
    ds = load_libero_hdf5(path, tmp_path / "out", progress=False)
    want = torch.from_numpy(demo["agentview_rgb"][:, ::-1, ::-1].astype(np.uint8).copy()).permute(0, 3, 1, 2)
    assert ds.data[IMAGE_KEY].dtype == torch.uint8 and torch.equal(ds.data[IMAGE_KEY], want)
    demo["agentview_rgb"] = demo["agentview_rgb"].astype(np.float32) / 255
    path = write_libero_hdf5(tmp_path / "float_demo.hdf5", "x", [demo])
    with pytest.raises(ValueError, match=r"float_demo.hdf5:data/demo_0/obs/agentview_rgb is float32; images must be uint8"):
        load_libero_hdf5(path, tmp_path / "out2", progress=False)


# -- bookkeeping columns -------------------------------------------------------------------------
def test_rows_sorted_by_frame_index_and_source_index_kept(tmp_path, episodes):
    # out-of-order rows used to stay out of order, and the source episode index was renumbered away
    root = write_lerobot(tmp_path / "src", episodes)
    table = pq.read_table(_parquet(root, 0))
    pq.write_table(table.take(pa.array(np.random.default_rng(0).permutation(table.num_rows))), _parquet(root, 0))
    ds = load_lerobot(root, tmp_path / "out", episodes=[3, 0], progress=False)
    ep = ds.episode(1)
    assert torch.equal(ep[ACTION_KEY], episodes[0][0]["actions"])
    assert torch.equal(ep[IMAGE_KEY], episodes[0][0]["image"].permute(0, 3, 1, 2))
    assert [e["source_episode"] for e in ds.episodes] == [3, 0]
    assert ds.data["source_episode"].tolist() == [3] * 17 + [0] * 20


def test_wrong_episode_index_and_duplicate_frames_refused(tmp_path, episodes):
    # a wrong episode_index used to be accepted
    root = write_lerobot(tmp_path / "src", episodes)
    table = pq.read_table(_parquet(root, 1))
    col = table.column_names.index("episode_index")
    pq.write_table(table.set_column(col, "episode_index", pa.array([1, 1, 2, 1, 1])), _parquet(root, 1))
    with pytest.raises(LeRobotFormatError, match=r"episode 1 \(data/chunk-000/episode_000001.parquet\): rows carry episode_index \[2\]"):
        load_lerobot(root, tmp_path / "out", progress=False)
    col = table.column_names.index("frame_index")
    pq.write_table(table.set_column(col, "frame_index", pa.array([0, 1, 1, 3, 4])), _parquet(root, 1))
    with pytest.raises(LeRobotFormatError, match=r"frame_index is not 0..4 \(duplicates \[1\]"):
        load_lerobot(root, tmp_path / "out", progress=False)


# -- replay buffer -------------------------------------------------------------------------------
def test_slice_batches_are_full_by_default(tmp_path, episodes):
    # strict_length used to default to False: episodes shorter than the slice gave short batches (60 of 64)
    ds = load_lerobot(write_lerobot(tmp_path / "src", episodes), tmp_path / "out", progress=False)
    rb = ds.replay_buffer(batch_size=64, slice_len=8)
    torch.manual_seed(0)
    for _ in range(10):
        batch = rb.sample()
        assert batch.shape == (64,)
        assert set(batch["episode"].tolist()) <= {0, 3}  # the 5- and 1-frame episodes are too short


# -- image cells holding a path ------------------------------------------------------------------
def test_image_path_cells_relative_to_the_dataset_root(tmp_path, monkeypatch):
    # paths used to be opened relative to the working directory
    frames = make_episode(3, 0)
    root = write_lerobot(tmp_path / "src", [(frames, "pick")])
    table = pq.read_table(_parquet(root, 0))
    cells = []
    for t, img in enumerate(frames["image"].numpy()):
        rel = f"images/image/episode_000000/frame_{t:06d}.png"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(root / rel)
        cells.append({"bytes": None, "path": rel})
    table = table.set_column(table.column_names.index("image"), "image", pa.array(cells, type=table.schema.field("image").type))
    pq.write_table(table, _parquet(root, 0))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    ds = load_lerobot(root, tmp_path / "out", progress=False)
    assert torch.equal(ds.data[IMAGE_KEY], frames["image"].permute(0, 3, 1, 2))
    assert torch.equal(ds.data[WRIST_IMAGE_KEY], frames["wrist_image"].permute(0, 3, 1, 2))


# -- HDF5 instruction fallback -------------------------------------------------------------------
def test_hdf5_instruction_from_file_name(tmp_path):
    # a file without problem_info used to fail with KeyError
    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    demo = make_demo(2, 0)
    with h5py.File(path, "w") as f:
        for k, v in demo.items():
            f.create_dataset(f"data/demo_0/{'actions' if k == 'actions' else 'obs/' + k}", data=v)
    ds = load_libero_hdf5(path, tmp_path / "out", progress=False)
    assert ds.tasks == ["turn on the stove"]
    assert torch.equal(ds.data[STATE_KEY][:, :3], torch.from_numpy(demo["ee_pos"].astype(np.float32)))


# -- overwrite -----------------------------------------------------------------------------------
def test_overwrite_deletes_only_the_conversion(tmp_path, episodes):
    # overwrite=True used to delete the whole output folder
    root = write_lerobot(tmp_path / "src", episodes)
    out = tmp_path / "out"
    load_lerobot(root, out, progress=False)
    (out / "notes.txt").write_text("mine")
    (out / "latents").mkdir()
    ds = load_lerobot(root, out, chunk_size=8, overwrite=True, progress=False)
    assert ds.data["vla_action", "chunk"].shape[1] == 8
    assert (out / "notes.txt").read_text() == "mine" and (out / "latents").is_dir()
