"""Read and write datasets in the LeRobot v2.x on-disk layout, offline.

Layout (``physical-intelligence/libero`` and the authors' re-rendered LIBERO
sets use it)::

    meta/info.json        fps, features (dtype / shape), data_path, video_path, totals
    meta/episodes.jsonl   {"episode_index", "tasks", "length"} per line
    meta/tasks.jsonl      {"task_index", "task"} per line
    meta/stats.json       per-feature min / max / mean / std
    data/chunk-{c:03d}/episode_{e:06d}.parquet
    videos/chunk-{c:03d}/{feature}/episode_{e:06d}.mp4   (video features only)

Each parquet row is one frame: numeric features as lists, ``image`` features
as a ``{"bytes", "path"}`` struct of PNG/JPEG bytes, plus ``timestamp``,
``frame_index``, ``episode_index``, ``index`` and ``task_index``.

Why not :class:`torchrl.data.datasets.LeRobotExperienceReplay`: in torchrl
0.15 it reads the on-disk format only through ``huggingface_hub.snapshot_download``
(a hub repo id, no local folder) plus the ``datasets`` package, and decodes
video only with ``torchcodec``, which has no build for this torch. Its
``from_columns`` path needs the columns in memory and builds an in-memory
storage. So :func:`load_lerobot` reads the files with ``pyarrow`` / Pillow /
PyAV and writes a memory-mapped :class:`~nowwam.data.FrameDataset`, whose
replay buffer has the same TorchRL sampling (``SliceSampler`` over episodes).

:class:`LeRobotWriter` writes exactly this layout, one episode at a time, so a
scripted expert can stream successful episodes into a dataset that
:func:`load_lerobot` (or LeRobot itself) reads back.
"""
from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from nowwam.data.dataset import FrameDataset, build_frame_dataset, files_fingerprint, key_to_str
from nowwam.data.video import VIDEO_CODECS, decode_video, encode_video
from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY

__all__ = ["LIBERO_LEROBOT_KEY_MAP", "LeRobotWriter", "load_lerobot", "read_lerobot_episode", "LeRobotFormatError"]

#: LeRobot feature name -> nowwam key for the LIBERO LeRobot datasets.
LIBERO_LEROBOT_KEY_MAP: dict[str, NestedKey] = {
    "image": IMAGE_KEY,
    "wrist_image": WRIST_IMAGE_KEY,
    "state": STATE_KEY,
    "actions": ACTION_KEY,
}

_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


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


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class _Meta:
    """Parsed ``meta/`` of a LeRobot v2.x dataset."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.info = _read_json(root / "meta" / "info.json")
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v2"):
            raise LeRobotFormatError(
                f"LeRobot dataset {root}: codebase_version {version!r} in meta/info.json is not supported; "
                "nowwam reads the v2.x layout (per-episode parquet + episodes.jsonl)."
            )
        for field in ("fps", "features"):
            if field not in self.info:
                raise LeRobotFormatError(f"LeRobot dataset {root}: meta/info.json has no {field!r} field.")
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.chunks_size = int(self.info.get("chunks_size", 1000))
        self.data_path = self.info.get("data_path", _DATA_PATH)
        self.video_path = self.info.get("video_path") or _VIDEO_PATH
        self.episodes = sorted(_read_jsonl(root / "meta" / "episodes.jsonl"), key=lambda r: int(r["episode_index"]))
        tasks = _read_jsonl(root / "meta" / "tasks.jsonl") if (root / "meta" / "tasks.jsonl").exists() else []
        self.tasks = {int(r["task_index"]): str(r["task"]) for r in tasks}
        stats_path = root / "meta" / "stats.json"
        self.stats = _read_json(stats_path) if stats_path.exists() else {}

    def parquet_file(self, episode: int) -> Path:
        return self.root / self.data_path.format(episode_chunk=episode // self.chunks_size, episode_index=episode)

    def video_file(self, feature: str, episode: int) -> Path:
        return self.root / self.video_path.format(episode_chunk=episode // self.chunks_size, video_key=feature, episode_index=episode)


def _decode_image(value: Any, where: str) -> np.ndarray:
    from PIL import Image

    if isinstance(value, dict):
        data = value.get("bytes")
        if data is None and value.get("path"):
            data = Path(value["path"]).read_bytes()
    else:
        data = value
    if data is None:
        raise LeRobotFormatError(f"LeRobot dataset: empty image at {where}.")
    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"))
    except Exception as err:
        raise LeRobotFormatError(f"LeRobot dataset: cannot decode image at {where}: {type(err).__name__}: {err}") from err


def _column_to_tensor(column: Any, name: str, where: str) -> torch.Tensor:
    pa, _ = _pq()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        values = column.to_pylist()
        try:
            arr = np.asarray(values)
        except ValueError as err:
            raise LeRobotFormatError(f"LeRobot dataset: ragged column {name!r} in {where}.") from err
    else:
        arr = column.to_numpy(zero_copy_only=False)
    if arr.dtype == object:
        raise LeRobotFormatError(f"LeRobot dataset: column {name!r} in {where} is not numeric (got {column.type}).")
    return torch.from_numpy(np.ascontiguousarray(arr))


def read_lerobot_episode(
    root: str | os.PathLike,
    episode_index: int,
    *,
    key_map: Mapping[str, NestedKey] = LIBERO_LEROBOT_KEY_MAP,
    _meta: _Meta | None = None,
) -> tuple[dict[NestedKey, torch.Tensor], int]:
    """Read one episode of a LeRobot v2.x dataset into nowwam keys.

    Args:
        root: dataset folder (holding ``meta/`` and ``data/``).
        episode_index: the episode to read.
        key_map: LeRobot feature name -> nowwam key. Only mapped features are
            read. Images (``image`` or ``video`` features) come back as
            ``uint8 [T, 3, H, W]``; numeric features keep their stored shape.

    Returns:
        ``(arrays, task_index)``.
    """
    root = Path(root)
    meta = _meta or _Meta(root)
    rows = {int(r["episode_index"]): r for r in meta.episodes}
    if episode_index not in rows:
        raise KeyError(f"LeRobot dataset {root}: episode {episode_index} not in meta/episodes.jsonl.")
    length = int(rows[episode_index]["length"])
    missing = [f for f in key_map if f not in meta.features]
    if missing:
        raise KeyError(f"LeRobot dataset {root}: features {missing} of the key map are not in meta/info.json; available: {sorted(meta.features)}.")
    _, pq = _pq()
    path = meta.parquet_file(episode_index)
    if not path.is_file():
        raise FileNotFoundError(f"LeRobot dataset: episode {episode_index} parquet file {path} not found.")
    parquet_cols = [f for f in key_map if meta.features[f].get("dtype") != "video"]
    try:
        table = pq.read_table(path)
    except Exception as err:
        raise LeRobotFormatError(f"LeRobot dataset: cannot read parquet file {path}: {type(err).__name__}: {err}") from err
    needed = parquet_cols + ["task_index"] + [c for c in ("timestamp",) if any(meta.features[f].get("dtype") == "video" for f in key_map)]
    absent = [c for c in needed if c not in table.column_names]
    if absent:
        raise LeRobotFormatError(f"LeRobot dataset: parquet file {path} lacks columns {absent}; it has {table.column_names}.")
    if table.num_rows != length:
        raise LeRobotFormatError(f"LeRobot dataset: parquet file {path} has {table.num_rows} rows but meta/episodes.jsonl says episode {episode_index} has length {length}.")
    out: dict[NestedKey, torch.Tensor] = {}
    for feature, key in key_map.items():
        spec = meta.features[feature]
        dtype = spec.get("dtype")
        shape = tuple(spec.get("shape", ()))
        if dtype == "video":
            vpath = meta.video_file(feature, episode_index)
            frames = decode_video(vpath)
            ts = table.column("timestamp").to_numpy(zero_copy_only=False)
            idx = np.rint(np.asarray(ts, dtype=np.float64) * meta.fps).astype(np.int64)
            if idx.min() < 0 or idx.max() >= len(frames):
                raise LeRobotFormatError(
                    f"LeRobot dataset: video file {vpath} has {len(frames)} frames but the timestamps of {path} "
                    f"reach frame {int(idx.max())} (fps {meta.fps})."
                )
            value = torch.from_numpy(frames[idx])
        elif dtype == "image":
            col = table.column(feature).to_pylist()
            value = torch.from_numpy(np.stack([_decode_image(v, f"{path} row {i} column {feature!r}") for i, v in enumerate(col)]))
        else:
            value = _column_to_tensor(table.column(feature), feature, str(path))
            if shape and tuple(value.shape[1:]) != shape and not (shape == (1,) and value.ndim == 1):
                raise LeRobotFormatError(f"LeRobot dataset: column {feature!r} of {path} has per-frame shape {tuple(value.shape[1:])}, meta/info.json says {shape}.")
        if dtype in ("image", "video"):
            if value.ndim != 4 or value.shape[-1] != 3:
                raise LeRobotFormatError(f"LeRobot dataset: {feature!r} of episode {episode_index} decodes to shape {tuple(value.shape)}, expected [T, H, W, 3].")
            if shape and len(shape) == 3:
                hwc = shape if shape[-1] == 3 else (shape[1], shape[2], shape[0])
                if tuple(value.shape[1:]) != tuple(hwc):
                    raise LeRobotFormatError(f"LeRobot dataset: {feature!r} of episode {episode_index} has frames {tuple(value.shape[1:])}, meta/info.json says {shape}.")
            value = value.permute(0, 3, 1, 2).contiguous()
        if key in out:
            raise ValueError(f"LeRobot key map sends two features to {key!r}.")
        out[key] = value
    task_col = table.column("task_index").to_numpy(zero_copy_only=False)
    if len(set(task_col.tolist())) != 1:
        # nowwam keys tasks per episode; LIBERO episodes carry a single task
        raise LeRobotFormatError(f"LeRobot dataset: episode {episode_index} ({path}) mixes task indices {sorted(set(task_col.tolist()))}.")
    return out, int(task_col[0])


def load_lerobot(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] = LIBERO_LEROBOT_KEY_MAP,
    episodes: Sequence[int] | None = None,
    chunk_size: int | None = 16,
    pad: str = "repeat",
    pad_action_dim: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> FrameDataset:
    """Convert a local LeRobot v2.x dataset into a memory-mapped :class:`FrameDataset`.

    The conversion runs once: a second call with the same source files and
    options reopens ``out_dir`` without reading the source again (the check
    uses :func:`~nowwam.data.dataset.files_fingerprint`).

    Args:
        root: the LeRobot dataset folder.
        out_dir: where the converted frames go.
        key_map: LeRobot feature name -> nowwam key (only mapped features are
            read); must map something to ``"action"``.
        episodes: subset of episode indices (default: all).
        chunk_size / pad / pad_action_dim: see
            :func:`~nowwam.data.dataset.build_frame_dataset`.
        overwrite: replace a conversion of another source / other options.
        progress: show a tqdm bar.

    Examples:
        >>> import tempfile, torch
        >>> from nowwam.data import LeRobotWriter
        >>> src, dst = tempfile.mkdtemp(), tempfile.mkdtemp()
        >>> with LeRobotWriter(src, fps=10, camera_features=["image"]) as w:
        ...     _ = w.add_episode({"image": torch.zeros(3, 8, 8, 3, dtype=torch.uint8),
        ...                        "state": torch.zeros(3, 8), "actions": torch.ones(3, 7)}, task="pick")
        >>> ds = load_lerobot(src, dst, key_map={"image": ("observation", "image"), "actions": "action"},
        ...                   progress=False)
        >>> ds.data["observation", "image"].shape, ds.tasks
        (torch.Size([3, 3, 8, 8]), ['pick'])
    """
    root = Path(root)
    meta = _Meta(root)
    if ACTION_KEY not in key_map.values():
        raise ValueError(f"load_lerobot: the key map must send a feature to {ACTION_KEY!r}; got {dict(key_map)}.")
    missing = [f for f in key_map if f not in meta.features]
    if missing:
        raise KeyError(f"load_lerobot: features {missing} of the key map are not in {root / 'meta' / 'info.json'}; available: {sorted(meta.features)}.")
    known = [int(r["episode_index"]) for r in meta.episodes]
    chosen = known if episodes is None else [int(e) for e in episodes]
    unknown = sorted(set(chosen) - set(known))
    if unknown:
        raise KeyError(f"load_lerobot: episodes {unknown[:10]} not in {root / 'meta' / 'episodes.jsonl'}.")
    lengths = {int(r["episode_index"]): int(r["length"]) for r in meta.episodes}
    files = [root / "meta" / n for n in ("info.json", "episodes.jsonl", "tasks.jsonl", "stats.json") if (root / "meta" / n).exists()]
    for e in chosen:
        p = meta.parquet_file(e)
        if not p.is_file():
            raise FileNotFoundError(f"load_lerobot: episode {e} parquet file {p} not found.")
        files.append(p)
        files += [meta.video_file(f, e) for f in key_map if meta.features[f].get("dtype") == "video"]
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"load_lerobot: {f} not found.")
    options = {
        "reader": "lerobot", "key_map": {k: key_to_str(v) for k, v in key_map.items()}, "episodes": chosen,
        "chunk_size": chunk_size, "pad": pad, "pad_action_dim": pad_action_dim,
    }
    fingerprint = files_fingerprint(root, files, extra=options)
    if overwrite and (Path(out_dir) / "nowwam_dataset.json").exists():
        shutil.rmtree(out_dir)
    existing = FrameDataset.check_existing(out_dir, fingerprint)
    if existing is not None:
        return existing
    # dense task table in task_index order (indices may have gaps)
    task_ids = sorted(meta.tasks)
    remap = {t: i for i, t in enumerate(task_ids)}

    def _episodes():
        for e in chosen:
            arrays, task = read_lerobot_episode(root, e, key_map=key_map, _meta=meta)
            if task not in remap:
                raise LeRobotFormatError(f"load_lerobot: episode {e} has task_index {task} not in {root / 'meta' / 'tasks.jsonl'}.")
            yield arrays, remap[task]

    return build_frame_dataset(
        _episodes(),
        total_frames=sum(lengths[e] for e in chosen),
        out_dir=out_dir,
        tasks=[meta.tasks[t] for t in task_ids],
        fingerprint=fingerprint,
        info={"fps": meta.fps, "source_root": str(root), "source_stats": meta.stats, "key_map": options["key_map"]},
        chunk_size=chunk_size,
        pad=pad,
        pad_action_dim=pad_action_dim,
        progress=progress,
        source=f"LeRobot dataset {root}",
    )


# -- writer ----------------------------------------------------------------------
def _to_numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


class LeRobotWriter:
    """Write episodes in the LeRobot v2.x layout, one episode at a time.

    After every :meth:`save_episode` the ``meta/`` files describe exactly the
    episodes saved so far (written atomically), so a crash mid-episode leaves a
    readable dataset without it. A scripted expert uses it like this::

        with LeRobotWriter(root, fps=10, camera_features=["image", "wrist_image"]) as w:
            for rollout in rollouts:
                for step in rollout:
                    w.add_frame({"image": ..., "wrist_image": ..., "state": ..., "actions": ...})
                if success:
                    w.save_episode(task=instruction)
                else:
                    w.clear_episode()

    or hands whole episodes to :meth:`add_episode`, or TorchRL rollouts (nowwam
    keys) to :meth:`add_episode_td`.

    Args:
        root: dataset folder (created).
        fps: control frequency.
        camera_features: feature names holding images (``uint8`` ``[H, W, 3]``
            or ``[3, H, W]`` per frame).
        video: store cameras as MP4 (``True``) or as PNG bytes in the parquet.
        video_codec: one of :data:`~nowwam.data.video.VIDEO_CODECS`. The default
            ``"libx264rgb"`` is lossless.
        robot_type: recorded in ``info.json``.
        chunks_size: episodes per ``chunk-XXX`` folder.
        mode: ``"create"`` (the folder must not hold a dataset), ``"append"``
            (continue an existing dataset with the same features), or
            ``"overwrite"``.

    Examples:
        >>> import tempfile, torch
        >>> root = tempfile.mkdtemp()
        >>> with LeRobotWriter(root, fps=10, camera_features=["image"], video=True) as w:
        ...     for t in range(4):
        ...         w.add_frame({"image": torch.zeros(3, 16, 16, dtype=torch.uint8), "actions": torch.full((7,), t)})
        ...     w.save_episode(task="open the drawer")
        0
        >>> sorted(p.name for p in (Path(root) / "meta").iterdir())
        ['episodes.jsonl', 'info.json', 'stats.json', 'tasks.jsonl']
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        fps: float,
        camera_features: Sequence[str] = ("image", "wrist_image"),
        video: bool = False,
        video_codec: str = "libx264rgb",
        robot_type: str = "unknown",
        chunks_size: int = 1000,
        mode: str = "create",
    ) -> None:
        if mode not in ("create", "append", "overwrite"):
            raise ValueError(f"LeRobotWriter: mode must be 'create', 'append' or 'overwrite', got {mode!r}.")
        if video and video_codec not in VIDEO_CODECS:
            raise ValueError(f"LeRobotWriter: unknown video codec {video_codec!r}; expected one of {sorted(VIDEO_CODECS)}.")
        self.root = Path(root)
        self.fps = float(fps)
        self.camera_features = list(camera_features)
        self.video = video
        self.video_codec = video_codec
        self.robot_type = robot_type
        self.chunks_size = int(chunks_size)
        self._frames: list[dict[str, np.ndarray]] = []
        self.features: dict[str, dict] | None = None
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self._stats: dict[str, dict[str, np.ndarray]] = {}
        self.total_frames = 0
        info_path = self.root / "meta" / "info.json"
        if info_path.exists():
            if mode == "create":
                raise FileExistsError(f"LeRobotWriter: {info_path} exists; pass mode='append' or mode='overwrite'.")
            if mode == "overwrite":
                for sub in ("meta", "data", "videos"):
                    shutil.rmtree(self.root / sub, ignore_errors=True)
            else:
                self._load_existing()
        (self.root / "meta").mkdir(parents=True, exist_ok=True)

    # -- appending to an existing dataset -----------------------------------------
    def _load_existing(self) -> None:
        meta = _Meta(self.root)
        self.features = {k: v for k, v in meta.features.items() if k not in _BOOKKEEPING}
        video_feats = [k for k, v in self.features.items() if v.get("dtype") == "video"]
        image_feats = [k for k, v in self.features.items() if v.get("dtype") in ("image", "video")]
        if sorted(image_feats) != sorted(self.camera_features) or bool(video_feats) != self.video and image_feats:
            raise ValueError(
                f"LeRobotWriter: cannot append to {self.root}: it stores cameras {image_feats} "
                f"({'video' if video_feats else 'image'}), this writer was given {self.camera_features} "
                f"({'video' if self.video else 'image'})."
            )
        if abs(meta.fps - self.fps) > 1e-9:
            raise ValueError(f"LeRobotWriter: cannot append to {self.root}: its fps is {meta.fps}, this writer's is {self.fps}.")
        self.tasks = {v: k for k, v in meta.tasks.items()}
        self.episodes = [dict(r) for r in meta.episodes]
        self.total_frames = sum(int(r["length"]) for r in self.episodes)
        for name, s in meta.stats.items():
            if "count" not in s:
                continue
            n = np.asarray(s["count"], dtype=np.float64).reshape(-1)[0]
            flat = {k: np.asarray(s[k], dtype=np.float64).reshape(-1) for k in ("min", "max", "mean", "std")}
            mean, std = flat["mean"], flat["std"]
            self._stats[name] = {"min": flat["min"], "max": flat["max"],
                                 "sum": mean * n, "sumsq": (std**2 + mean**2) * n, "count": np.asarray(n)}

    # -- frames ---------------------------------------------------------------------
    def _prepare(self, name: str, value: Any) -> np.ndarray:
        arr = _to_numpy(value)
        if name in self.camera_features:
            if arr.ndim != 3:
                raise ValueError(f"LeRobotWriter: camera {name!r} must be [H, W, 3] or [3, H, W], got shape {arr.shape}.")
            if arr.shape[0] == 3 and arr.shape[-1] != 3:
                arr = arr.transpose(1, 2, 0)
            if arr.shape[-1] != 3 or arr.dtype != np.uint8:
                raise ValueError(f"LeRobotWriter: camera {name!r} must be uint8 with 3 channels, got {arr.dtype} {arr.shape}.")
            return np.ascontiguousarray(arr)
        if arr.dtype.kind == "f":
            arr = arr.astype(np.float32)
            if not np.isfinite(arr).all():
                raise ValueError(f"LeRobotWriter: feature {name!r} contains NaN or inf.")
        return arr

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Buffer one frame (``{feature: value}``) of the current episode."""
        if frame.keys() & set(_BOOKKEEPING):
            raise ValueError(f"LeRobotWriter: {sorted(frame.keys() & set(_BOOKKEEPING))} are written by the writer itself.")
        prepared = {k: self._prepare(k, v) for k, v in frame.items()}
        if self._frames and prepared.keys() != self._frames[0].keys():
            raise KeyError(f"LeRobotWriter: frame has features {sorted(prepared)}, the episode's first frame had {sorted(self._frames[0])}.")
        for cam in self.camera_features:
            if cam not in prepared:
                raise KeyError(f"LeRobotWriter: frame lacks camera feature {cam!r}.")
        self._frames.append(prepared)

    def clear_episode(self) -> None:
        """Drop the buffered frames (e.g. an unsuccessful scripted rollout)."""
        self._frames = []

    def add_episode(self, frames: Mapping[str, Any], task: str) -> int:
        """Save a whole episode given as ``{feature: array [T, ...]}``; returns its index."""
        lengths = {k: len(v) for k, v in frames.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"LeRobotWriter.add_episode: features have different lengths {lengths}.")
        self.clear_episode()
        for t in range(next(iter(lengths.values()))):
            self.add_frame({k: v[t] for k, v in frames.items()})
        return self.save_episode(task)

    def add_episode_td(self, td: TensorDictBase, task: str, key_map: Mapping[str, NestedKey] = LIBERO_LEROBOT_KEY_MAP) -> int:
        """Save an episode from a ``[T]`` TensorDict in nowwam keys (inverse of the key map)."""
        frames = {}
        for feature, key in key_map.items():
            value = td.get(key, None)
            if value is None:
                raise KeyError(f"LeRobotWriter.add_episode_td: rollout lacks {key!r} (feature {feature!r}).")
            frames[feature] = value
        return self.add_episode(frames, task)

    def _feature_spec(self, name: str, arr: np.ndarray) -> dict:
        if name in self.camera_features:
            spec = {"dtype": "video" if self.video else "image", "shape": list(arr.shape[1:]), "names": ["height", "width", "channel"]}
            if self.video:
                spec["info"] = {"video.fps": self.fps, "video.codec": self.video_codec, "video.pix_fmt": VIDEO_CODECS[self.video_codec][0],
                                "video.height": int(arr.shape[1]), "video.width": int(arr.shape[2]), "video.channels": 3, "has_audio": False}
            return spec
        return {"dtype": str(arr.dtype), "shape": list(arr.shape[1:]) or [1], "names": None}

    def save_episode(self, task: str) -> int:
        """Write the buffered frames as the next episode; returns its index."""
        if not self._frames:
            raise ValueError("LeRobotWriter.save_episode: no frames buffered.")
        pa, pq = _pq()
        cols = {k: np.stack([f[k] for f in self._frames]) for k in self._frames[0]}
        t = len(self._frames)
        specs = {k: self._feature_spec(k, v) for k, v in cols.items()}
        if self.features is None:
            self.features = specs
        elif {k: (v["dtype"], v["shape"]) for k, v in specs.items()} != {k: (v["dtype"], list(v["shape"])) for k, v in self.features.items()}:
            raise ValueError(f"LeRobotWriter: episode features {specs} differ from the dataset's {self.features}.")
        ep = len(self.episodes)
        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        chunk = ep // self.chunks_size
        arrays = {}
        for name, arr in cols.items():
            if name in self.camera_features:
                if self.video:
                    encode_video(arr, self.root / _VIDEO_PATH.format(episode_chunk=chunk, video_key=name, episode_index=ep), self.fps, self.video_codec)
                else:
                    arrays[name] = pa.array([{"bytes": _png_bytes(img), "path": None} for img in arr],
                                            type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
                self._update_stats(name, arr.transpose(0, 3, 1, 2).reshape(t, 3, -1).astype(np.float64) / 255.0, image=True)
            else:
                arrays[name] = pa.array(list(arr)) if arr.ndim > 1 else pa.array(arr)
                self._update_stats(name, arr.reshape(t, -1).astype(np.float64))
        arrays["timestamp"] = pa.array((np.arange(t) / self.fps).astype(np.float32))
        arrays["frame_index"] = pa.array(np.arange(t, dtype=np.int64))
        arrays["episode_index"] = pa.array(np.full(t, ep, dtype=np.int64))
        arrays["index"] = pa.array(np.arange(self.total_frames, self.total_frames + t, dtype=np.int64))
        arrays["task_index"] = pa.array(np.full(t, self.tasks[task], dtype=np.int64))
        path = self.root / _DATA_PATH.format(episode_chunk=chunk, episode_index=ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(pa.table(arrays), tmp)
        os.replace(tmp, path)
        self.episodes.append({"episode_index": ep, "tasks": [task], "length": t})
        self.total_frames += t
        self._frames = []
        self._write_meta()
        return ep

    def _update_stats(self, name: str, x: np.ndarray, image: bool = False) -> None:
        # images: per-channel statistics over all pixels, in [0, 1] (LeRobot's convention)
        if image:
            flat = x.transpose(1, 0, 2).reshape(3, -1).T
        else:
            flat = x
        s = {"min": flat.min(0), "max": flat.max(0), "sum": flat.sum(0), "sumsq": (flat**2).sum(0), "count": np.asarray(float(flat.shape[0]))}
        old = self._stats.get(name)
        if old is not None:
            s = {"min": np.minimum(old["min"], s["min"]), "max": np.maximum(old["max"], s["max"]), "sum": old["sum"] + s["sum"],
                 "sumsq": old["sumsq"] + s["sumsq"], "count": old["count"] + s["count"]}
        self._stats[name] = s

    def _write_meta(self) -> None:
        meta = self.root / "meta"
        stats = {}
        for name, s in self._stats.items():
            n = float(s["count"])
            mean = s["sum"] / n
            std = np.sqrt(np.maximum(s["sumsq"] / n - mean**2, 0.0))
            entry = {"min": s["min"], "max": s["max"], "mean": mean, "std": std}
            if self.features[name]["dtype"] in ("image", "video"):
                entry = {k: v.reshape(3, 1, 1) for k, v in entry.items()}
            stats[name] = {k: v.tolist() for k, v in entry.items()} | {"count": [int(n)]}
        features = dict(self.features)
        features.update({
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        })
        n_ep = len(self.episodes)
        n_video = sum(1 for v in self.features.values() if v["dtype"] == "video")
        info = {
            "codebase_version": "v2.0", "robot_type": self.robot_type, "total_episodes": n_ep,
            "total_frames": self.total_frames, "total_tasks": len(self.tasks), "total_videos": n_video * n_ep,
            "total_chunks": (n_ep - 1) // self.chunks_size + 1 if n_ep else 0, "chunks_size": self.chunks_size,
            "fps": self.fps, "splits": {"train": f"0:{n_ep}"}, "data_path": _DATA_PATH,
            "video_path": _VIDEO_PATH if n_video else None, "features": features,
        }
        _write_atomic(meta / "tasks.jsonl", "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in sorted(self.tasks.items(), key=lambda x: x[1])))
        _write_atomic(meta / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in self.episodes))
        _write_atomic(meta / "stats.json", json.dumps(stats, indent=1))
        # info.json last: it is what readers open first
        _write_atomic(meta / "info.json", json.dumps(info, indent=1))

    def close(self) -> None:
        """Finish; raises if frames of an unsaved episode are still buffered."""
        if self._frames:
            n = len(self._frames)
            self._frames = []
            raise RuntimeError(f"LeRobotWriter.close: {n} buffered frames were neither saved nor cleared.")

    def __enter__(self) -> "LeRobotWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


def _png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()
