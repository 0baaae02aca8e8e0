"""LeRobot v3.0 layout (many episodes per file), written by the independent test writer."""
from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from data_helpers import four_episodes, make_episode
from lerobot_v3_writer import write_lerobot_v3
from nowwam.data import LEROBOT_LAYOUT, LeRobotFormatError, load_datasets, load_lerobot
from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY

LEROBOT_NAMES = {"image": "observation.images.image", "wrist_image": "observation.images.wrist_image",
                 "state": "observation.state", "actions": "action"}


def _check_episode(ds, i, frames, task):
    ep = ds.episode(i)
    assert torch.equal(ep[IMAGE_KEY], frames["image"].permute(0, 3, 1, 2))
    assert torch.equal(ep[WRIST_IMAGE_KEY], frames["wrist_image"].permute(0, 3, 1, 2))
    assert torch.equal(ep[STATE_KEY], frames["state"])
    assert torch.equal(ep[ACTION_KEY], frames["actions"])
    assert ds.tasks[int(ep["task_index"][0])] == task
    assert ep["frame"].tolist() == list(range(len(frames["actions"])))


def test_v3_images_several_episodes_per_file_exact(tmp_path):
    eps = four_episodes()
    # 2 episodes per data file, 1 file per chunk (chunk-000/file-000, chunk-001/file-000), 3 episodes per meta file,
    # rows stored out of order inside each file
    root = write_lerobot_v3(tmp_path / "v3", eps, chunks_size=1, shuffle_rows=True)
    assert (root / "data" / "chunk-001" / "file-000.parquet").is_file()
    assert (root / "meta" / "episodes" / "chunk-001" / "file-000.parquet").is_file()
    ds = load_lerobot(root, tmp_path / "out", progress=False)
    assert len(ds) == 43 and ds.tasks == ["pick up the bowl", "put the cup on the plate"]
    for i, (frames, task) in enumerate(eps):
        _check_episode(ds, i, frames, task)
    assert ds.info["codebase_version"] == "v3.0"


def test_v3_video_lerobot_layout_exact(tmp_path):
    eps = four_episodes()
    # videos group 3 episodes per mp4 (the second episode of file 0 starts at 2.0 s), data 2 per parquet
    root = write_lerobot_v3(tmp_path / "v3", eps, names=LEROBOT_NAMES, video=True)
    assert (root / "videos" / "observation.images.wrist_image" / "chunk-000" / "file-001.mp4").is_file()
    ds = load_datasets([root], tmp_path / "out", gripper=None, progress=False)  # layout guessed: LeRobot names
    assert ds.info["key_map"] == {k: ".".join(v) if isinstance(v, tuple) else v for k, v in LEROBOT_LAYOUT.items()}
    for i, (frames, task) in enumerate(eps):
        _check_episode(ds, i, frames, task)


def test_v3_subset_keeps_source_episode_and_names_errors(tmp_path):
    eps = four_episodes()
    eps[2] = (dict(eps[2][0], actions=torch.full((1, 7), float("nan"))), eps[2][1])
    root = write_lerobot_v3(tmp_path / "v3", eps)
    ds = load_lerobot(root, tmp_path / "out", episodes=[3, 1], progress=False)
    assert ds.data["source_episode"].unique().tolist() == [1, 3]
    assert [e["source_episode"] for e in ds.episodes] == [3, 1]
    _check_episode(ds, 0, *eps[3])
    with pytest.raises(ValueError, match=r"episode 2 \(data/chunk-000/file-001.parquet\), key 'action' contains NaN"):
        load_lerobot(root, tmp_path / "out2", episodes=[2], progress=False)


def test_v3_bookkeeping_validated(tmp_path):
    eps = [(make_episode(4, 0), "a"), (make_episode(3, 1), "a")]
    root = write_lerobot_v3(tmp_path / "v3", eps)
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    index = table.column("index").to_pylist()
    index[5] = 99  # a row of episode 1 claims another global index
    pq.write_table(table.set_column(table.column_names.index("index"), "index", pa.array(index)), path)
    with pytest.raises(LeRobotFormatError, match=r"episode 1 \(data/chunk-000/file-000.parquet\): the rows' index column"):
        load_lerobot(root, tmp_path / "out", progress=False)


def test_v3_tasks_parquet_with_pandas_index_column(tmp_path):
    root = write_lerobot_v3(tmp_path / "v3", [(make_episode(2, 0), "open the drawer")], task_column="__index_level_0__")
    assert load_lerobot(root, tmp_path / "out", progress=False).tasks == ["open the drawer"]


def test_v3_video_timestamps_past_the_episode_refused(tmp_path):
    eps = [(make_episode(4, 0), "a"), (make_episode(3, 1), "a")]
    root = write_lerobot_v3(tmp_path / "v3", eps, video=True)
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    # says episode 0 has 3 frames in the mp4 (0.3 exclusive or 0.2 inclusive both would), the rows have 4
    rows[0]["videos/image/to_timestamp"] = 0.2
    pq.write_table(pa.Table.from_pylist(rows), path)
    with pytest.raises(LeRobotFormatError, match=r"episode 0 \(data/chunk-000/file-000.parquet\): timestamps reach 0.300 s"):
        load_lerobot(root, tmp_path / "out", progress=False)


def test_v3_inclusive_to_timestamp_loads_the_same_frames(tmp_path):
    """Other tools write to_timestamp as the last frame's time: the frames are in the mp4, so it loads, exactly."""
    eps = [(make_episode(4, 0, smooth=True), "a"), (make_episode(3, 1, smooth=True), "a"), (make_episode(5, 2, smooth=True), "b")]
    exclusive = load_lerobot(write_lerobot_v3(tmp_path / "ex", eps, video=True), tmp_path / "o1", progress=False)
    inclusive = load_lerobot(write_lerobot_v3(tmp_path / "in", eps, video=True, inclusive_to_timestamp=True),
                             tmp_path / "o2", progress=False)
    for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
        assert torch.equal(inclusive.data[key], exclusive.data[key])
    assert len(inclusive) == 12


def test_v3_video_timestamps_reaching_the_next_episode_refused(tmp_path):
    eps = [(make_episode(4, 0), "a"), (make_episode(3, 1), "a")]
    root = write_lerobot_v3(tmp_path / "v3", eps, video=True, inclusive_to_timestamp=True)
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[1]["videos/image/from_timestamp"] = 0.3  # episode 1 claims episode 0's last frame
    pq.write_table(pa.Table.from_pylist(rows), path)
    with pytest.raises(LeRobotFormatError, match=r"episode 0 .*timestamps reach 0.300 s .* where the next episode's frames start"):
        load_lerobot(root, tmp_path / "out", episodes=[0], progress=False)
