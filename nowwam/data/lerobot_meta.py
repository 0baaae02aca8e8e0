"""The ``meta/`` folder of a LeRobot dataset, v2.x or v3.0, as one episode table.

v2.x (one episode per file)::

    meta/info.json, meta/episodes.jsonl, meta/tasks.jsonl, meta/stats.json
    data/chunk-{c:03d}/episode_{e:06d}.parquet
    videos/chunk-{c:03d}/{feature}/episode_{e:06d}.mp4

v3.0 (many episodes per file)::

    meta/info.json, meta/stats.json
    meta/tasks.parquet                              task string + task_index
    meta/episodes/chunk-{c:03d}/file-{f:03d}.parquet one row per episode:
        episode_index, tasks, length, data/chunk_index, data/file_index,
        dataset_from_index, dataset_to_index (global ``index`` range),
        videos/{feature}/chunk_index, videos/{feature}/file_index,
        videos/{feature}/from_timestamp, videos/{feature}/to_timestamp
    data/chunk-{c:03d}/file-{f:03d}.parquet          rows of several episodes
    videos/{feature}/chunk-{c:03d}/file-{f:03d}.mp4  several episodes back to back

:class:`LeRobotMeta` reads either into :class:`EpisodeRef` rows that say
where each episode's rows and video frames are, so the episode reader in
:mod:`nowwam.data.lerobot` does not care about the version.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nowwam.hub_cache import check_links, hub_repository

__all__ = ["EpisodeRef", "LeRobotFormatError", "LeRobotMeta"]

_V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
_V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
_V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


class LeRobotFormatError(ValueError):
    """A LeRobot dataset file is missing, corrupted, or disagrees with ``meta/``."""


def _pq():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover
        raise ImportError("nowwam.data.lerobot needs pyarrow: `pip install pyarrow`.") from err
    return pa, pq


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"LeRobot dataset: {path} not found.")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotFormatError(f"LeRobot dataset: corrupted JSON in {path}: {err}.") from err


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"LeRobot dataset: {path} not found.")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise LeRobotFormatError(f"LeRobot dataset: corrupted line {lineno} of {path}: {err}.") from err
    return rows


def _read_parquet_rows(path: Path) -> list[dict]:
    _, pq = _pq()
    try:
        return pq.read_table(path).to_pylist()
    except Exception as err:
        raise LeRobotFormatError(f"LeRobot dataset: cannot read parquet file {path}: {type(err).__name__}: {err}") from err


@dataclass
class EpisodeRef:
    """Where one episode lives.

    Attributes:
        index: the episode's ``episode_index``.
        length: its number of frames (from ``meta/``).
        data_file: the parquet file holding its rows.
        index_range: v3.0 ``(dataset_from_index, dataset_to_index)``: the global
            ``index`` values of its rows; ``None`` for v2.x.
        videos: ``{feature: (mp4 file, from_timestamp)}``: the frame of row
            ``timestamp = t`` is the one shown at ``from_timestamp + t``.
        video_ends: v3.0 ``{feature: to_timestamp}``: where the episode ends
            in the mp4. LeRobot writes it exclusive (``from + length / fps``);
            other tools write it inclusive (the last frame's time), so the
            reader accepts timestamps up to half a frame past it.
        video_next: v3.0 ``{feature: from_timestamp}`` of the episode that
            follows this one in the same mp4 (absent for the last): no frame
            of this episode may reach it.
    """

    index: int
    length: int
    data_file: Path
    index_range: tuple[int, int] | None = None
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)
    video_ends: dict[str, float] = field(default_factory=dict)
    video_next: dict[str, float] = field(default_factory=dict)

    def describe(self, root: Path) -> str:
        """``"episode 2 (data/chunk-000/episode_000002.parquet)"``, for error messages."""
        try:
            rel = self.data_file.relative_to(root)
        except ValueError:
            rel = self.data_file
        return f"episode {self.index} ({rel})"


class LeRobotMeta:
    """Parsed ``meta/`` of a LeRobot v2.x or v3.0 dataset.

    Attributes:
        root: the dataset folder.
        version: ``codebase_version`` (``"v2.0"``, ``"v2.1"``, ``"v3.0"``).
        fps / features / stats: from ``info.json`` / ``stats.json``.
        tasks: ``{task_index: instruction}``.
        episodes: ``{episode_index: EpisodeRef}`` in ``episode_index`` order.
        meta_files: the ``meta/`` files (for the fingerprint).
    """

    def __init__(self, root: str | Path, *, link_check: bool = True) -> None:
        self.root = Path(root)
        meta = self.root / "meta"
        if not self.root.is_dir():
            raise FileNotFoundError(f"LeRobot dataset: folder {self.root} not found.")
        # a snapshot in the hub's cache: its links stay in the cache root (link_check=False: already checked here,
        # e.g. a reader's DataLoader worker re-reading what its parent checked; the walk visits every file)
        if link_check and hub_repository(self.root) is not None:
            check_links(self.root, "LeRobot dataset file")
        self.info = _read_json(meta / "info.json")
        self.version = str(self.info.get("codebase_version", ""))
        for name in ("fps", "features"):
            if name not in self.info:
                raise LeRobotFormatError(f"LeRobot dataset {self.root}: meta/info.json has no {name!r} field.")
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.chunks_size = int(self.info.get("chunks_size", 1000))
        stats_path = meta / "stats.json"
        self.stats = _read_json(stats_path) if stats_path.exists() else {}
        if self.version.startswith("v2"):
            self._read_v2()
        elif self.version.startswith("v3"):
            self._read_v3()
        else:
            raise LeRobotFormatError(
                f"LeRobot dataset {self.root}: codebase_version {self.version!r} in meta/info.json is not supported; "
                "nowwam reads v2.x (per-episode parquet + episodes.jsonl) and v3.0 (meta/episodes/ parquet)."
            )
        self.meta_files = sorted(p for p in meta.rglob("*") if p.is_file() and not p.name.endswith(".tmp"))
        #: the last data parquet read (v3.0 files hold many consecutive episodes)
        self.table_cache: dict[Path, Any] = {}

    def video_features(self) -> list[str]:
        return [k for k, v in self.features.items() if v.get("dtype") == "video"]

    # -- v2.x ---------------------------------------------------------------
    def _read_v2(self) -> None:
        data_path = self.info.get("data_path") or _V2_DATA_PATH
        video_path = self.info.get("video_path") or _V2_VIDEO_PATH
        rows = sorted(_read_jsonl(self.root / "meta" / "episodes.jsonl"), key=lambda r: int(r["episode_index"]))
        tasks_path = self.root / "meta" / "tasks.jsonl"
        self.tasks = {int(r["task_index"]): str(r["task"]) for r in (_read_jsonl(tasks_path) if tasks_path.exists() else [])}
        self.episodes: dict[int, EpisodeRef] = {}
        for r in rows:
            e = int(r["episode_index"])
            chunk = e // self.chunks_size
            videos = {f: (self.root / video_path.format(episode_chunk=chunk, video_key=f, episode_index=e), 0.0)
                      for f in self.video_features()}
            self.episodes[e] = EpisodeRef(e, int(r["length"]), self.root / data_path.format(episode_chunk=chunk, episode_index=e),
                                          None, videos)

    # -- v3.0 ---------------------------------------------------------------
    def _read_v3(self) -> None:
        data_path = self.info.get("data_path") or _V3_DATA_PATH
        video_path = self.info.get("video_path") or _V3_VIDEO_PATH
        meta = self.root / "meta"
        files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"LeRobot v3.0 dataset {self.root}: no meta/episodes/chunk-*/file-*.parquet files.")
        tasks_path = meta / "tasks.parquet"
        if not tasks_path.is_file():
            raise FileNotFoundError(f"LeRobot v3.0 dataset {self.root}: {tasks_path} not found.")
        self.tasks = {}
        for row in _read_parquet_rows(tasks_path):
            # LeRobot writes the task string as the pandas index ("task" or "__index_level_0__")
            text = row.get("task", row.get("__index_level_0__"))
            if "task_index" not in row or not isinstance(text, str):
                raise LeRobotFormatError(f"LeRobot dataset: {tasks_path} needs a 'task_index' and a 'task' column; got {sorted(row)}.")
            self.tasks[int(row["task_index"])] = text
        self.episodes = {}
        for path in files:
            for row in _read_parquet_rows(path):
                where = f"{path} (episode {row.get('episode_index')})"
                need = ["episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"]
                for f in self.video_features():
                    need += [f"videos/{f}/chunk_index", f"videos/{f}/file_index", f"videos/{f}/from_timestamp"]
                missing = [c for c in need if row.get(c) is None]
                if missing:
                    raise LeRobotFormatError(f"LeRobot dataset: {where} lacks episode metadata {missing}.")
                e = int(row["episode_index"])
                if e in self.episodes:
                    raise LeRobotFormatError(f"LeRobot dataset: episode {e} appears twice in meta/episodes/ (again in {path}).")
                lo, hi = int(row["dataset_from_index"]), int(row["dataset_to_index"])
                if hi - lo != int(row["length"]):
                    raise LeRobotFormatError(f"LeRobot dataset: {where}: dataset_to_index - dataset_from_index = {hi - lo} "
                                             f"but length = {row['length']}.")
                videos = {
                    f: (self.root / video_path.format(video_key=f, chunk_index=int(row[f"videos/{f}/chunk_index"]),
                                                      file_index=int(row[f"videos/{f}/file_index"])),
                        float(row[f"videos/{f}/from_timestamp"]))
                    for f in self.video_features()
                }
                ends = {f: float(row[f"videos/{f}/to_timestamp"]) for f in self.video_features()
                        if row.get(f"videos/{f}/to_timestamp") is not None}
                data_file = self.root / data_path.format(chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"]))
                self.episodes[e] = EpisodeRef(e, int(row["length"]), data_file, (lo, hi), videos, ends)
        self.episodes = dict(sorted(self.episodes.items()))
        for f in self.video_features():  # where the next episode of the same mp4 starts
            by_file: dict[Path, list[tuple[float, int]]] = {}
            for e, ref in self.episodes.items():
                if f in ref.videos:
                    by_file.setdefault(ref.videos[f][0], []).append((ref.videos[f][1], e))
            for starts in by_file.values():
                starts.sort()
                for (_, e), (nxt, _) in zip(starts, starts[1:]):
                    self.episodes[e].video_next[f] = nxt
