"""Raw LIBERO HDF5 demos -> FrameDataset."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from data_helpers import make_demo, write_libero_hdf5
from nowwam.data import load_libero_hdf5
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY


@pytest.fixture
def demo_files(tmp_path):
    a = [make_demo(9, 0), make_demo(1, 1), make_demo(4, 2)]
    b = [make_demo(6, 3)]
    (tmp_path / "src").mkdir()
    write_libero_hdf5(tmp_path / "src" / "pick_bowl_demo.hdf5", "pick up the  black bowl", a)
    write_libero_hdf5(tmp_path / "src" / "put_cup_demo.hdf5", "put the cup on the plate", b)
    return tmp_path / "src", a, b


def test_roundtrip_exact_with_rotation(tmp_path, demo_files):
    src, a, b = demo_files
    ds = load_libero_hdf5(src, tmp_path / "out", progress=False)
    assert ds.tasks == ["pick up the black bowl", "put the cup on the plate"]  # whitespace normalised
    assert len(ds) == 20 and len(ds.episodes) == 4
    for i, demo in enumerate(a + b):
        ep = ds.episode(i)
        want = torch.from_numpy(demo["agentview_rgb"][:, ::-1, ::-1].copy()).permute(0, 3, 1, 2)
        assert torch.equal(ep[IMAGE_KEY], want)
        assert torch.equal(ep[WRIST_IMAGE_KEY], torch.from_numpy(demo["eye_in_hand_rgb"][:, ::-1, ::-1].copy()).permute(0, 3, 1, 2))
        state = np.concatenate([demo["ee_pos"], demo["ee_ori"], demo["gripper_states"]], -1).astype(np.float32)
        assert torch.equal(ep[STATE_KEY], torch.from_numpy(state))
        assert torch.equal(ep[ACTION_KEY], torch.from_numpy(demo["actions"].astype(np.float32)))
        assert ep["task_index"].unique().tolist() == [0 if i < 3 else 1]
    single = ds.episode(1)
    assert single[ACTION_CHUNK_KEY].shape == (1, 16, 7) and single[ACTION_IS_PAD_KEY].sum() == 15


def test_no_rotation_and_custom_map(tmp_path, demo_files):
    src, a, _ = demo_files
    ds = load_libero_hdf5(src / "pick_bowl_demo.hdf5", tmp_path / "out", rotate_180=False, max_demos_per_file=2, progress=False,
                          key_map={"obs/agentview_rgb": IMAGE_KEY, "obs/joint_states": STATE_KEY, "actions": ACTION_KEY})
    assert len(ds.episodes) == 2
    assert torch.equal(ds.episode(0)[IMAGE_KEY], torch.from_numpy(a[0]["agentview_rgb"]).permute(0, 3, 1, 2))
    assert ds.episode(0)[STATE_KEY].shape == (9, 7)


def test_errors_name_the_file(tmp_path, demo_files):
    src, _, _ = demo_files
    with pytest.raises(KeyError, match="obs/missing"):
        load_libero_hdf5(src, tmp_path / "out", key_map={"obs/missing": STATE_KEY, "actions": ACTION_KEY}, progress=False)
    bad = tmp_path / "bad_demo.hdf5"
    bad.write_bytes(b"garbage" * 10)
    with pytest.raises(ValueError, match="bad_demo.hdf5"):
        load_libero_hdf5(bad, tmp_path / "out", progress=False)
    nodata = tmp_path / "nodata.hdf5"
    with h5py.File(nodata, "w") as f:
        f.create_dataset("other/demo_0/actions", data=np.zeros((2, 7)))
    with pytest.raises(KeyError, match="nodata.hdf5 has no 'data' group"):
        load_libero_hdf5(nodata, tmp_path / "out", progress=False)
    nan = write_libero_hdf5(tmp_path / "nan.hdf5", "x", [dict(make_demo(3, 0), actions=np.full((3, 7), np.nan))])
    with pytest.raises(ValueError, match="NaN"):
        load_libero_hdf5(nan, tmp_path / "out2", progress=False)
