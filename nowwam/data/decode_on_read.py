"""Camera frames decoded from the dataset's own mp4 files when sampled, not stored.

For the online-augmentation path (the authors' recipe: augment the raw frames
and VAE-encode every batch) the frames need not be converted at all: the
numeric features (state, action, chunks, bookkeeping) are converted as usual
into a small :class:`~nowwam.data.FrameDataset`, and :class:`DecodeOnRead`
serves each sampled row with its cameras decoded from the LeRobot dataset's
mp4 files, so the disk holds only the dataset itself.

Decoding is per episode and seeks: a frame's timestamp is the episode's
``from_timestamp`` plus the row's ``timestamp`` (as the converting reader
computes it), the decoder seeks to the keyframe before it and decodes forward
to it, keeping every frame it decoded in a small LRU cache (consecutive frames
of one episode, as a slice sampler draws them, decode once). Frames are the
ones :func:`~nowwam.data.video.decode_video_at` picks (the nearest within half
a frame), resized like the converting readers resize
(:func:`~nowwam.data.frame_size.resize_frames`): decode-on-read and a memmap
conversion serve the same pixels.

The mp4 files must lie under the dataset's folder, as the converting reader
requires (:func:`~nowwam.data.fingerprint.files_fingerprint`): an absolute or
``..`` ``video_path`` in ``meta/info.json`` (a dataset someone sent you, or one
edited by hand) would serve another dataset's frames under this one's actions,
and is refused by name. As there, the path is compared as written first (the
hub's cache keeps every file as a link into ``blobs/``), then resolved.

:class:`DecodeOnRead` is a map-style :class:`torch.utils.data.Dataset` for a
:class:`~torch.utils.data.DataLoader` with worker processes (each worker opens
its own files; nothing open is pickled); :meth:`DecodeOnRead.loader` builds one.
"""
from __future__ import annotations

import bisect
import os
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey

from nowwam.data.dataset import FrameDataset
from nowwam.data.frame_size import frame_size_pair, resize_frames
from nowwam.data.layouts import layout_for_features, parse_key_map
from nowwam.data.lerobot import _episode_rows, load_lerobot
from nowwam.data.lerobot_meta import LeRobotFormatError, LeRobotMeta
from nowwam.data.video import _av

__all__ = ["DecodeOnRead", "load_lerobot_decode_on_read"]


def _under(path: Path, root: Path) -> bool:
    """Whether ``path`` is under ``root``, as written (links kept) or resolved (a root given through a link)."""
    for candidate, base in ((Path(os.path.abspath(path)), Path(os.path.abspath(root))), (path.resolve(), root.resolve())):
        if base in candidate.parents:
            return True
    return False


class _FrameDecoder:
    """Seek-and-decode of single frames with an LRU cache of decoded frames (one per worker process)."""

    def __init__(self, fps: float, cache_frames: int = 64, open_files: int = 8) -> None:
        self.tol = 0.5 / float(fps)
        self.cache: OrderedDict[tuple[str, float], np.ndarray] = OrderedDict()
        self.cache_frames = int(cache_frames)
        self.containers: OrderedDict[str, Any] = OrderedDict()
        self.open_files = int(open_files)

    def _container(self, path: str):
        c = self.containers.pop(path, None)
        if c is None:
            c = _av().open(path)
            if len(self.containers) >= self.open_files:
                self.containers.popitem(last=False)[1].close()
        self.containers[path] = c
        return c

    def frame(self, path: str, ts: float, where: str) -> np.ndarray:
        """The frame shown at ``ts`` seconds (nearest within half a frame), ``uint8 [H, W, 3]``."""
        near = [(abs(t - ts), k) for k in self.cache if k[0] == path and abs((t := k[1]) - ts) <= self.tol + 1e-9]
        if near:
            key = min(near)[1]
            self.cache.move_to_end(key)
            return self.cache[key]
        container = self._container(path)
        stream = container.streams.video[0]
        start = ts - self.tol
        try:
            container.seek(max(int(start / stream.time_base), 0), stream=stream, backward=True, any_frame=False)
            best = None
            for frame in container.decode(stream):
                t = frame.time
                if t is None or t < start:
                    continue
                if t > ts + self.tol:
                    break
                arr = frame.to_ndarray(format="rgb24")
                self._put((path, float(t)), arr)
                if best is None or abs(t - ts) < best[0]:
                    best = (abs(t - ts), arr)
        except Exception as err:  # PyAV raises several error types
            raise ValueError(f"decode on read: cannot decode {path} at {ts:.3f} s ({where}): {type(err).__name__}: {err}") from err
        if best is None:
            raise ValueError(f"decode on read: video file {path} has no frame at {ts:.3f} s ({where}).")
        return best[1]

    def _put(self, key, arr) -> None:
        self.cache[key] = arr
        self.cache.move_to_end(key)
        while len(self.cache) > self.cache_frames:
            self.cache.popitem(last=False)

    def close(self) -> None:
        for c in self.containers.values():
            c.close()
        self.containers.clear()


class DecodeOnRead(torch.utils.data.Dataset):
    """Rows of a converted dataset, with the cameras decoded from the LeRobot mp4 files on read.

    Args:
        dataset: the conversion of ``root``'s numeric features (what
            :func:`load_lerobot_decode_on_read` writes).
        root: the LeRobot dataset (v2.x or v3.0) the rows come from.
        cameras: LeRobot ``video`` feature -> nowwam key.
        image_size: resize the decoded frames to this side or ``(H, W)``
            (as the converting readers do); ``None``: the mp4's size.
        cache_frames: decoded frames kept per worker (LRU).
        keys: the dataset keys each row carries (default: all).
        meta: the dataset's :class:`~nowwam.data.lerobot_meta.LeRobotMeta`, when the caller read it already.

    Examples:
        >>> import tempfile, torch
        >>> from nowwam.data import LeRobotWriter
        >>> src = tempfile.mkdtemp()
        >>> with LeRobotWriter(src, fps=10, camera_features=["observation.images.image"], video=True) as w:
        ...     _ = w.add_episode({"observation.images.image": torch.zeros(4, 8, 8, 3, dtype=torch.uint8),
        ...                        "observation.state": torch.zeros(4, 2), "action": torch.zeros(4, 2)}, task="pick")
        >>> rows = load_lerobot_decode_on_read(src, tempfile.mkdtemp(), gripper=None, progress=False)
        >>> batch = next(iter(rows.loader(batch_size=2, num_workers=0)))
        >>> batch["observation", "image"].shape, batch["action"].shape
        (torch.Size([2, 3, 8, 8]), torch.Size([2, 2]))
    """

    def __init__(self, dataset: FrameDataset, root: str | os.PathLike, cameras: Mapping[str, NestedKey], *,
                 image_size: int | Sequence[int] | None = None, cache_frames: int = 64,
                 keys: Sequence[NestedKey] | None = None, meta: LeRobotMeta | None = None) -> None:
        self.dataset, self.root, self.cameras = dataset, Path(root), dict(cameras)
        self.size = frame_size_pair(image_size)
        self.cache_frames = int(cache_frames)
        self.keys = list(keys) if keys is not None else None
        meta = meta if meta is not None else LeRobotMeta(self.root)
        not_video = [f for f in self.cameras if meta.features.get(f, {}).get("dtype") != "video"]
        if not_video:
            raise ValueError(f"DecodeOnRead: {not_video} are not video features of {self.root / 'meta' / 'info.json'}.")
        self.fps = meta.fps
        self.starts = [int(r["start"]) for r in dataset.episodes]
        # per episode of the conversion: (source episode, {feature: (mp4, from_timestamp)}), the timestamps lazily
        self.refs = []
        for row in dataset.episodes:
            e = int(row["source_episode"])
            ref = meta.episodes.get(e)
            if ref is None or ref.length != int(row["length"]):
                raise LeRobotFormatError(f"DecodeOnRead: episode {e} of {dataset.path} ({row['length']} frames) is not "
                                         f"in {self.root / 'meta'} with that length: the conversion is of another dataset.")
            for f in self.cameras:
                if not _under(Path(ref.videos[f][0]), self.root):
                    raise LeRobotFormatError(
                        f"DecodeOnRead: the video of {f!r} for episode {e} is {ref.videos[f][0]}, not under the dataset "
                        f"{self.root} (video_path {meta.info.get('video_path')!r} in {self.root / 'meta' / 'info.json'}); "
                        "a dataset's videos must be its own files, named relative to its folder.")
            self.refs.append((e, {f: (str(ref.videos[f][0]), float(ref.videos[f][1])) for f in self.cameras}))
        self._meta = meta
        self._timestamps: dict[int, np.ndarray] = {}
        self._decoder: _FrameDecoder | None = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_decoder"], state["_timestamps"] = None, {}  # each worker opens its own files
        state["_meta"] = None
        return state

    def __len__(self) -> int:
        return len(self.dataset)

    def _episode_timestamps(self, i: int) -> np.ndarray:
        ts = self._timestamps.get(i)
        if ts is None:
            if self._meta is None:
                self._meta = LeRobotMeta(self.root, link_check=False)  # checked when the reader was built
            e = self.refs[i][0]
            ref = self._meta.episodes[e]
            table = _episode_rows(self._meta, ref, ref.describe(self.root))
            ts = np.asarray(table.column("timestamp").to_numpy(zero_copy_only=False), dtype=np.float64)
            self._timestamps[i] = ts
        return ts

    def __getitem__(self, index: int) -> TensorDict:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"DecodeOnRead: row {index} outside the {len(self)} rows of {self.dataset.path}.")
        if self._decoder is None:
            self._decoder = _FrameDecoder(self.fps, self.cache_frames)
        ep = bisect.bisect_right(self.starts, index) - 1
        frame = index - self.starts[ep]
        ts = float(self._episode_timestamps(ep)[frame])
        row = self.dataset.data[index]
        row = (row.select(*self.keys) if self.keys is not None else row).to_tensordict()
        for feature, key in self.cameras.items():
            path, start = self.refs[ep][1][feature]
            img = self._decoder.frame(path, start + ts, f"episode {self.refs[ep][0]} frame {frame}, {feature!r}")
            img = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
            row.set(key, resize_frames(img, self.size) if self.size is not None else img.contiguous())
        return row

    def loader(self, batch_size: int, *, num_workers: int = 0, seed: int = 0, shuffle: bool = True,
               **kwargs: Any) -> torch.utils.data.DataLoader:
        """A :class:`~torch.utils.data.DataLoader` of ``[batch_size]`` TensorDicts (rows decoded in its workers)."""
        generator = torch.Generator().manual_seed(seed)
        return torch.utils.data.DataLoader(self, batch_size=batch_size, shuffle=shuffle, generator=generator,
                                           num_workers=num_workers, collate_fn=torch.stack,
                                           persistent_workers=num_workers > 0, **kwargs)


def load_lerobot_decode_on_read(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] | str | None = None,
    image_size: int | Sequence[int] | None = None,
    cache_frames: int = 64,
    **kwargs: Any,
) -> DecodeOnRead:
    """Convert a LeRobot dataset's numeric features only, and serve its video cameras decoded on read.

    Args:
        root: the LeRobot dataset folder.
        out_dir: where the (small) conversion of the numeric features goes.
        key_map: as :func:`~nowwam.data.load_lerobot` (default: guessed); its
            ``video`` features are decoded on read, the others converted.
        image_size: see :class:`DecodeOnRead`.
        cache_frames: see :class:`DecodeOnRead`.
        kwargs: passed to :func:`~nowwam.data.load_lerobot` (``chunk_size``,
            ``gripper``, ``episodes``, ...).
    """
    meta = LeRobotMeta(Path(root))
    km = parse_key_map(key_map) if key_map is not None else layout_for_features(meta.features, str(root))
    cameras = {f: k for f, k in km.items() if meta.features.get(f, {}).get("dtype") == "video"}
    if not cameras:
        raise ValueError(f"load_lerobot_decode_on_read: {root} has no video features in the key map {sorted(km)}; "
                         "its frames are in the parquet: use load_lerobot.")
    rest = {f: k for f, k in km.items() if f not in cameras}
    ds = load_lerobot(root, out_dir, key_map=rest, **kwargs)
    return DecodeOnRead(ds, root, cameras, image_size=image_size, cache_frames=cache_frames, meta=meta)
