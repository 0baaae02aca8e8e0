"""Several datasets in one run: LeRobot v2.x + v3.0 folders and HDF5 files / folders together."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from data_helpers import four_episodes, make_demo, make_episode, write_lerobot, write_libero_hdf5
from lerobot_v3_writer import write_lerobot_v3
from nowwam.data import DatasetMismatchError, DatasetSpec, load_datasets, parse_key_map, resolve_hdf5_files
from nowwam.data import lerobot as lerobot_mod
from nowwam.data.layouts import get_layout
from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY

LEROBOT_NAMES = {"image": "observation.images.image", "wrist_image": "observation.images.wrist_image",
                 "state": "observation.state", "actions": "action"}


@pytest.fixture
def four_sources(tmp_path):
    v2_eps = four_episodes()[:2]
    v3_eps = [(make_episode(6, 10), "open the drawer"), (make_episode(3, 11), "pick up the bowl")]
    demos_a = [make_demo(4, 20, size=16), make_demo(2, 21, size=16)]
    demos_b = [make_demo(3, 22, size=16)]
    v2 = write_lerobot(tmp_path / "libero_goal_v2", v2_eps)
    v3 = write_lerobot_v3(tmp_path / "libero_10_v3", v3_eps, names=LEROBOT_NAMES, video=True)
    h5_file = write_libero_hdf5(tmp_path / "put_cup_demo.hdf5", "put the cup on the plate", demos_a)
    (tmp_path / "spatial").mkdir()
    write_libero_hdf5(tmp_path / "spatial" / "stack_demo.hdf5", "stack the blocks", demos_b)
    return [v2, v3, h5_file, tmp_path / "spatial"], (v2_eps, v3_eps, demos_a, demos_b)


def _hdf5_expected(demo):
    state = np.concatenate([demo["ee_pos"], demo["ee_ori"], demo["gripper_states"]], -1).astype(np.float32)
    return {
        IMAGE_KEY: torch.from_numpy(demo["agentview_rgb"][:, ::-1, ::-1].copy()).permute(0, 3, 1, 2),
        WRIST_IMAGE_KEY: torch.from_numpy(demo["eye_in_hand_rgb"][:, ::-1, ::-1].copy()).permute(0, 3, 1, 2),
        STATE_KEY: torch.from_numpy(state),
        ACTION_KEY: torch.from_numpy(demo["actions"].astype(np.float32)),
    }


def _lerobot_expected(frames):
    return {IMAGE_KEY: frames["image"].permute(0, 3, 1, 2), WRIST_IMAGE_KEY: frames["wrist_image"].permute(0, 3, 1, 2),
            STATE_KEY: frames["state"], ACTION_KEY: frames["actions"]}


def test_four_sources_one_dataset_exact(tmp_path, four_sources, monkeypatch):
    paths, (v2_eps, v3_eps, demos_a, demos_b) = four_sources
    ds = load_datasets(paths, tmp_path / "out", gripper=None, progress=False)
    expected = ([(_lerobot_expected(f), t, 0, e) for e, (f, t) in enumerate(v2_eps)]
                + [(_lerobot_expected(f), t, 1, e) for e, (f, t) in enumerate(v3_eps)]
                + [(_hdf5_expected(d), "put the cup on the plate", 2, e) for e, d in enumerate(demos_a)]
                + [(_hdf5_expected(d), "stack the blocks", 3, e) for e, d in enumerate(demos_b)])
    assert len(ds.episodes) == len(expected) and len(ds) == sum(len(x[0][ACTION_KEY]) for x in expected)
    # per-source task strings in one table (the shared "pick up the bowl" is one task)
    assert ds.tasks == ["pick up the bowl", "open the drawer", "put the cup on the plate", "stack the blocks"]
    for i, (want, task, source, source_episode) in enumerate(expected):
        ep = ds.episode(i)
        for key, value in want.items():
            assert torch.equal(ep[key], value), (i, key)
        assert ds.tasks[int(ep["task_index"][0])] == task
        assert ep["source"].unique().tolist() == [source] and ep["source_episode"].unique().tolist() == [source_episode]
    # min / max over the union
    actions = torch.cat([x[0][ACTION_KEY] for x in expected])
    assert ds.stats["action"]["min"] == actions.min(0).values.double().tolist()
    assert ds.stats["action"]["max"] == actions.max(0).values.double().tolist()
    assert [s["kind"] for s in ds.sources] == ["lerobot", "lerobot", "libero_hdf5", "libero_hdf5"]
    assert [s["path"] for s in ds.sources] == [str(p) for p in paths]
    # the instruction of each sampled frame is its source's
    batch = ds.replay_buffer(batch_size=32).sample()
    assert list(batch["language_instruction"]) == [ds.tasks[i] for i in batch["task_index"].tolist()]

    # reused without reading the sources again; a changed source is refused
    monkeypatch.setattr(lerobot_mod, "read_lerobot_episode", lambda *a, **k: pytest.fail("source read again"))
    assert len(load_datasets(paths, tmp_path / "out", gripper=None, progress=False)) == len(ds)
    monkeypatch.undo()
    write_libero_hdf5(paths[3] / "stack_demo.hdf5", "stack the blocks", [make_demo(5, 23, size=16)])
    with pytest.raises(DatasetMismatchError):
        load_datasets(paths, tmp_path / "out", gripper=None, progress=False)


def test_sources_that_disagree_are_named(tmp_path):
    a = write_lerobot(tmp_path / "a", [(make_episode(3, 0), "x")])
    b = write_lerobot(tmp_path / "b", [(make_episode(3, 1, size=8), "y")])
    with pytest.raises(ValueError, match=r"b: episode 0 \(data/chunk-000/episode_000000.parquet\), key .*'image'.* has shape \(3, 8, 8\)"):
        load_datasets([a, b], tmp_path / "out", gripper=None, progress=False)
    with pytest.raises(ValueError, match="datasets given twice"):
        load_datasets([a, a], tmp_path / "out", progress=False)
    with pytest.raises(FileNotFoundError, match="neither a LeRobot dataset"):
        load_datasets([tmp_path], tmp_path / "out", progress=False)
    with pytest.raises(ValueError, match="2 gripper conventions for 1 datasets"):
        load_datasets([a], tmp_path / "out", gripper=["pm1", "unit"], progress=False)


def test_custom_map_per_source_and_from_the_command_line(tmp_path):
    frames = make_episode(3, 0)
    root = write_lerobot(tmp_path / "cams", [({"observation.images.top": frames["image"], "observation.state": frames["state"],
                                               "action": frames["actions"]}, "x")], camera_features=["observation.images.top"])
    with pytest.raises(ValueError, match="match no named layout.*--features"):
        load_datasets([root], tmp_path / "out", progress=False)
    cli = "observation.images.top=observation.image,observation.state=observation.state,action=action"
    assert parse_key_map(cli) == {"observation.images.top": IMAGE_KEY, "observation.state": STATE_KEY, "action": ACTION_KEY}
    ds = load_datasets([DatasetSpec(root, key_map=cli)], tmp_path / "out", gripper=None, progress=False)
    assert torch.equal(ds.data[IMAGE_KEY], frames["image"].permute(0, 3, 1, 2))
    assert parse_key_map("lerobot") == get_layout("fast-wam")
    # one map per source
    ds = load_datasets([root, root2 := write_lerobot(tmp_path / "pi", [(frames, "y")])], tmp_path / "out2",
                       key_map=[cli, "image=observation.image,state=observation.state,actions=action"], gripper=None, progress=False)
    assert ds.tasks == ["x", "y"] and torch.equal(ds.episode(1)[IMAGE_KEY], ds.episode(0)[IMAGE_KEY])
    assert ds.sources[1]["path"] == str(root2)
    with pytest.raises(ValueError, match="expected feature=key"):
        parse_key_map("image")


def test_hdf5_files_and_folders_resolved(tmp_path):
    (tmp_path / "suite").mkdir()
    a = write_libero_hdf5(tmp_path / "suite" / "b_demo.hdf5", "b", [make_demo(2, 0)])
    b = write_libero_hdf5(tmp_path / "suite" / "a_demo.hdf5", "a", [make_demo(2, 1)])
    c = write_libero_hdf5(tmp_path / "c_demo.hdf5", "c", [make_demo(2, 2)])
    assert resolve_hdf5_files([tmp_path / "suite", c]) == [b, a, c]
    with pytest.raises(FileNotFoundError, match="no .hdf5 files in folder"):
        resolve_hdf5_files([_empty(tmp_path)])
    with pytest.raises(ValueError, match="files given twice"):
        resolve_hdf5_files([tmp_path / "suite", a])
    with pytest.raises(FileNotFoundError, match="neither a file nor a folder"):
        resolve_hdf5_files([tmp_path / "missing_demo.hdf5"])


def _empty(tmp_path):
    (tmp_path / "empty").mkdir()
    return tmp_path / "empty"
