"""A small LeRobot v3.0 writer for the tests, written from the published layout only.

It shares no code with :mod:`nowwam.data.lerobot`, so the reader is checked
against an independent writer::

    meta/info.json                                 codebase_version "v3.0", path templates, features
    meta/stats.json
    meta/tasks.parquet                             task (string) + task_index
    meta/episodes/chunk-{c:03d}/file-{f:03d}.parquet   one row per episode
    data/chunk-{c:03d}/file-{f:03d}.parquet        rows of several episodes
    videos/{key}/chunk-{c:03d}/file-{f:03d}.mp4    several episodes back to back
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from nowwam.data.video import encode_video

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _chunk_file(n: int, chunks_size: int) -> tuple[int, int]:
    return n // chunks_size, n % chunks_size


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_lerobot_v3(
    root: Path,
    episodes: list[tuple[dict, str]],
    *,
    fps: float = 10,
    cameras: tuple[str, ...] = ("image", "wrist_image"),
    names: dict[str, str] | None = None,
    video: bool = False,
    episodes_per_data_file: int = 2,
    episodes_per_video_file: int = 3,
    episodes_per_meta_file: int = 3,
    chunks_size: int = 1000,
    shuffle_rows: bool = False,
    task_column: str = "task",
    inclusive_to_timestamp: bool = False,
) -> Path:
    """Write ``episodes`` (``({feature: array [T, ...]}, task)``, images ``[T, H, W, 3]``) in the v3.0 layout.

    ``names`` renames the features (e.g. ``{"image": "observation.images.image"}``);
    ``shuffle_rows`` stores each data file's rows in a random order (the
    ``frame_index`` / ``index`` columns still say where each belongs).
    ``inclusive_to_timestamp`` writes ``videos/*/to_timestamp`` as the last
    frame's time (as some other tools do) instead of LeRobot's exclusive end.
    """
    root = Path(root)
    names = names or {}
    rename = lambda f: names.get(f, f)  # noqa: E731
    tasks: dict[str, int] = {}
    for _, task in episodes:
        tasks.setdefault(task, len(tasks))
    lengths = [len(next(iter(frames.values()))) for frames, _ in episodes]
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    ep_rows = [{"episode_index": e, "tasks": [task], "length": lengths[e],
                "dataset_from_index": int(starts[e]), "dataset_to_index": int(starts[e + 1])}
               for e, (_, task) in enumerate(episodes)]

    # data files: consecutive episodes, several per file
    rng = np.random.default_rng(0)
    for n, first in enumerate(range(0, len(episodes), episodes_per_data_file)):
        group = range(first, min(first + episodes_per_data_file, len(episodes)))
        cols: dict[str, list] = {}
        for e in group:
            frames, task = episodes[e]
            t = lengths[e]
            for feature, value in frames.items():
                value = np.asarray(value)
                if feature in cameras:
                    if video:
                        continue
                    cols.setdefault(rename(feature), []).extend({"bytes": _png(img), "path": None} for img in value)
                else:
                    cols.setdefault(rename(feature), []).extend(value.tolist())
            cols.setdefault("timestamp", []).extend((np.arange(t) / fps).astype(np.float32).tolist())
            cols.setdefault("frame_index", []).extend(range(t))
            cols.setdefault("episode_index", []).extend([e] * t)
            cols.setdefault("index", []).extend(range(starts[e], starts[e + 1]))
            cols.setdefault("task_index", []).extend([tasks[task]] * t)
        table = pa.table({k: pa.array(v) for k, v in cols.items()})
        if shuffle_rows:
            table = table.take(pa.array(rng.permutation(table.num_rows)))
        c, f = _chunk_file(n, chunks_size)
        path = root / DATA_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for e in group:
            ep_rows[e].update({"data/chunk_index": c, "data/file_index": f})

    # video files: grouped independently of the data files
    if video:
        for cam in cameras:
            for n, first in enumerate(range(0, len(episodes), episodes_per_video_file)):
                group = list(range(first, min(first + episodes_per_video_file, len(episodes))))
                c, f = _chunk_file(n, chunks_size)
                frames = np.concatenate([np.asarray(episodes[e][0][cam]) for e in group])
                encode_video(frames, root / VIDEO_PATH.format(video_key=rename(cam), chunk_index=c, file_index=f), fps)
                offset = 0
                for e in group:
                    ep_rows[e].update({f"videos/{rename(cam)}/chunk_index": c, f"videos/{rename(cam)}/file_index": f,
                                       f"videos/{rename(cam)}/from_timestamp": offset / fps,
                                       f"videos/{rename(cam)}/to_timestamp":
                                           (offset + lengths[e] - int(inclusive_to_timestamp)) / fps})
                    offset += lengths[e]

    # episode metadata, several parquet files
    for n, first in enumerate(range(0, len(episodes), episodes_per_meta_file)):
        rows = ep_rows[first:first + episodes_per_meta_file]
        c, f = _chunk_file(n, chunks_size)
        for r in rows:
            r.update({"meta/episodes/chunk_index": c, "meta/episodes/file_index": f})
        path = root / EPISODES_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)

    pq.write_table(pa.table({task_column: list(tasks), "task_index": list(tasks.values())}), root / "meta" / "tasks.parquet")
    frames0 = episodes[0][0]
    features = {}
    for feature, value in frames0.items():
        value = np.asarray(value)
        if feature in cameras:
            features[rename(feature)] = {"dtype": "video" if video else "image", "shape": list(value.shape[1:]),
                                         "names": ["height", "width", "channels"]}
        else:
            features[rename(feature)] = {"dtype": str(value.dtype), "shape": list(value.shape[1:]) or [1], "names": None}
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0", "robot_type": "panda", "total_episodes": len(episodes), "total_frames": int(starts[-1]),
        "total_tasks": len(tasks), "chunks_size": chunks_size, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
        "fps": fps, "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video else None, "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=1))
    (root / "meta" / "stats.json").write_text(json.dumps({}))
    return root
