"""Write episodes in the LeRobot v2.x layout (see :mod:`nowwam.data.lerobot_meta`).

:class:`LeRobotWriter` writes one episode at a time, so a scripted expert
can stream successful episodes into a dataset that
:func:`~nowwam.data.load_lerobot` (or LeRobot itself) reads back.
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

from nowwam.data.layouts import PHYSICAL_INTELLIGENCE_LAYOUT
from nowwam.data.lerobot_meta import LeRobotMeta, _pq, _read_jsonl
from nowwam.data.video import VIDEO_CODECS, encode_video
from nowwam.safe_write import atomic_write, resolve_inside

__all__ = ["LeRobotWriter"]

_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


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
        meta = LeRobotMeta(self.root)
        if not meta.version.startswith("v2"):
            raise ValueError(f"LeRobotWriter: cannot append to {self.root}: it is a LeRobot {meta.version} dataset; "
                             "this writer writes v2.0.")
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
        self.episodes = sorted(_read_jsonl(self.root / "meta" / "episodes.jsonl"), key=lambda r: int(r["episode_index"]))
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

    def add_episode_td(self, td: TensorDictBase, task: str, key_map: Mapping[str, NestedKey] = PHYSICAL_INTELLIGENCE_LAYOUT) -> int:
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
                    video_path = self.root / _VIDEO_PATH.format(episode_chunk=chunk, video_key=name, episode_index=ep)
                    video_path.parent.mkdir(parents=True, exist_ok=True)
                    resolve_inside(video_path.parent, self.root, "video folder")
                    encode_video(arr, video_path, self.fps, self.video_codec)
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
        buffer = pa.BufferOutputStream()
        pq.write_table(pa.table(arrays), buffer)
        atomic_write(path, buffer.getvalue().to_pybytes(), root=self.root)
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
        atomic_write(meta / "tasks.jsonl", "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in sorted(self.tasks.items(), key=lambda x: x[1])), root=self.root)
        atomic_write(meta / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in self.episodes), root=self.root)
        atomic_write(meta / "stats.json", json.dumps(stats, indent=1), root=self.root)
        # info.json last: it is what readers open first
        atomic_write(meta / "info.json", json.dumps(info, indent=1), root=self.root)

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
