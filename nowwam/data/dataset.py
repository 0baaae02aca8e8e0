"""A converted, memory-mapped frame dataset and the replay buffer built on it.

Every reader in :mod:`nowwam.data` (LeRobot, raw LIBERO HDF5) turns its source
into the same on-disk layout: one flat, episode-major, memory-mapped
:class:`~tensordict.TensorDict` of ``N`` frames plus a small JSON sidecar
(``nowwam_dataset.json``) holding the task table, the per-key statistics and
the source fingerprint. :class:`FrameDataset` opens that folder and serves it
as a TorchRL :class:`~torchrl.data.TensorDictReplayBuffer` over a
:class:`~torchrl.data.TensorStorage`, so sampling reads only the sampled rows
from disk.

Frame layout (all keys from :mod:`nowwam.keys`; cameras and state only where
the key map provides them):

* ``("observation", "image")``, ``("observation", "wrist_image")``: ``uint8 [N, 3, H, W]``
* ``("observation", "state")``: ``float32 [N, S]``
* ``"action"``: ``float32 [N, A]``
* ``("vla_action", "chunk")``: ``float32 [N, C, A]`` and ``"action_is_pad"``
  ``bool [N, C]`` (see :mod:`nowwam.data.chunking`)
* ``"action_dim_is_valid"``: ``bool [N, A]``
* ``"episode"``, ``"frame"``, ``"task_index"``: ``int64 [N]``
* ``"source"``, ``"source_episode"``: ``int64 [N]``, the source (position in
  the list of datasets of a multi-source run) and the episode's own index in
  that source (LeRobot ``episode_index``; for HDF5 the demo number)
* ``("next", "done")``: ``bool [N, 1]``, True on the last frame of an episode.

The language instruction is not stored per frame: the buffer's transform
looks ``task_index`` up in the task table and writes the string at
``"language_instruction"`` on every sampled batch.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import (
    ImmutableDatasetWriter,
    RandomSampler,
    SliceSampler,
    TensorDictReplayBuffer,
    TensorStorage,
)
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs.transforms import Compose, Transform

from nowwam.data.chunking import action_chunks
from nowwam.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM_MASK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    INSTRUCTION_KEY,
)

__all__ = [
    "EPISODE_KEY",
    "FRAME_KEY",
    "TASK_INDEX_KEY",
    "SOURCE_KEY",
    "SOURCE_EPISODE_KEY",
    "DONE_KEY",
    "FrameDataset",
    "TaskToInstruction",
    "DatasetMismatchError",
    "build_frame_dataset",
    "files_fingerprint",
    "remove_conversion",
    "key_to_str",
    "verify_memmap",
    "memmap_file_sizes",
]

#: Episode id of every frame ``int64 [N]`` (the slice sampler's trajectory key).
EPISODE_KEY: NestedKey = "episode"
#: Index of the frame inside its episode ``int64 [N]``.
FRAME_KEY: NestedKey = "frame"
#: Row of the task table ``int64 [N]``.
TASK_INDEX_KEY: NestedKey = "task_index"
#: Which source (dataset folder or HDF5 file set) of a multi-source run a frame comes from ``int64 [N]``.
SOURCE_KEY: NestedKey = "source"
#: The episode's index in its source (LeRobot ``episode_index``, or the demo's position) ``int64 [N]``.
SOURCE_EPISODE_KEY: NestedKey = "source_episode"
#: True on the last frame of each episode ``bool [N, 1]`` (TorchRL's TED layout).
DONE_KEY: NestedKey = ("next", "done")

_META_NAME = "nowwam_dataset.json"
_DATA_DIR = "frames"
_FORMAT_VERSION = 2  # 2: per-frame source / source_episode, named episodes


class DatasetMismatchError(RuntimeError):
    """A converted dataset or cache on disk does not match what was asked for."""


def key_to_str(key: NestedKey) -> str:
    """Dotted string form of a nested key, used in JSON sidecars.

    Examples:
        >>> key_to_str(("observation", "image")), key_to_str("action")
        ('observation.image', 'action')
    """
    return key if isinstance(key, str) else ".".join(key)


def _str_to_key(name: str) -> NestedKey:
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts


#: Bytes hashed at the start and at the end of a large file.
_EDGE_BLOCK = 1 << 16
#: Bytes hashed at each of the evenly spaced sample points inside a large file.
_SAMPLE_BLOCK = 1 << 12
#: Number of evenly spaced sample points inside a large file.
_SAMPLES = 16
#: Files smaller than this are hashed in full.
_FULL_HASH_BELOW = 1 << 20


def _relative_to(path: Path, root: Path) -> Path:
    """``path`` relative to ``root``.

    An absolute ``path`` is taken as is; a relative one is read relative to
    ``root`` if that file exists, else relative to the working directory (a
    reader given the relative root ``"data/libero"`` passes
    ``"data/libero/meta/info.json"``).
    """
    if not path.is_absolute() and (root / path).is_file():
        return path
    try:
        return path.resolve().relative_to(root.resolve())
    except ValueError as err:
        raise ValueError(f"files_fingerprint: {path} is not under the dataset root {root}.") from err


def files_fingerprint(root: str | os.PathLike, files: Iterable[str | os.PathLike], extra: Any = None) -> str:
    """Fingerprint of a set of files under ``root``, to detect a stale conversion.

    For every file, exactly this is hashed:

    * its path relative to ``root`` (``root`` and the files may be given as
      absolute paths or relative to the working directory),
    * its size in bytes and its modification time ``st_mtime_ns``,
    * its content: in full for a file under 1 MiB (metadata such as
      ``info.json``); for a larger file (parquet, mp4, hdf5) the first and the
      last 64 KiB plus 16 blocks of 4 KiB at evenly spaced offsets.

    Any edit through the file system updates ``st_mtime_ns``, so an edit that
    keeps the size is detected even where it falls between the sampled
    blocks; the sampled blocks also catch edits whose writer restored the
    modification time. A plain copy (``cp`` without ``-p``) changes the
    modification time and therefore the fingerprint: the copy is converted
    once more, which is slower but never serves stale frames. ``extra`` (any
    JSON-serialisable value, e.g. the read options) is hashed too.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "a.txt").write_text("hello")
        >>> fp = files_fingerprint(d, ["a.txt"])
        >>> _ = (d / "a.txt").write_text("hellO")
        >>> fp == files_fingerprint(d, ["a.txt"])
        False
    """
    root = Path(root)
    h = hashlib.sha256()
    rels = sorted({str(_relative_to(Path(f), root)) for f in files})
    for rel in rels:
        path = root / rel
        if not path.is_file():
            raise FileNotFoundError(f"files_fingerprint: missing file {path}.")
        st = path.stat()
        size = st.st_size
        h.update(f"{rel}\0{size}\0{st.st_mtime_ns}\0".encode())
        with open(path, "rb") as f:
            if size < _FULL_HASH_BELOW:
                h.update(f.read())
                continue
            h.update(f.read(_EDGE_BLOCK))
            for i in range(_SAMPLES):
                f.seek(_EDGE_BLOCK + (size - 2 * _EDGE_BLOCK - _SAMPLE_BLOCK) * i // max(_SAMPLES - 1, 1))
                h.update(f.read(_SAMPLE_BLOCK))
            f.seek(size - _EDGE_BLOCK)
            h.update(f.read(_EDGE_BLOCK))
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()[:20]


def remove_conversion(out_dir: str | os.PathLike) -> None:
    """Delete a conversion written by :func:`build_frame_dataset`, and nothing else.

    Removes only ``frames/``, an interrupted ``frames.tmp/`` and the
    ``nowwam_dataset.json`` sidecar, so an ``out_dir`` that also holds other
    files (a cache, a user's notes) keeps them.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "notes.txt").write_text("keep me"); (d / "frames").mkdir()
        >>> remove_conversion(d)
        >>> sorted(p.name for p in d.iterdir())
        ['notes.txt']
    """
    out_dir = Path(out_dir)
    for name in (_DATA_DIR, f"{_DATA_DIR}.tmp"):
        if (out_dir / name).is_dir():
            shutil.rmtree(out_dir / name)
    for name in (_META_NAME, _META_NAME + ".tmp"):
        if (out_dir / name).exists():
            (out_dir / name).unlink()


def memmap_file_sizes(folder: str | os.PathLike) -> dict[str, int]:
    """``{relative path: size}`` of every ``.memmap`` file under ``folder``."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*.memmap"))}


def verify_memmap(folder: str | os.PathLike, expected: Mapping[str, int], where: str) -> None:
    """Check the ``.memmap`` files under ``folder`` against recorded sizes.

    Must run *before* ``TensorDict.load_memmap``: that call maps files with
    their declared shape and silently zero-extends a truncated file, so a
    damaged copy would read as zeros instead of failing.

    Raises:
        DatasetMismatchError: naming the missing, extra or resized file.
    """
    have = memmap_file_sizes(folder)
    for rel, size in expected.items():
        if rel not in have:
            raise DatasetMismatchError(f"{where}: data file {Path(folder) / rel} is missing.")
        if have[rel] != size:
            raise DatasetMismatchError(f"{where}: data file {Path(folder) / rel} has {have[rel]} bytes, expected {size} (truncated or damaged).")
    extra = sorted(set(have) - set(expected))
    if extra:
        raise DatasetMismatchError(f"{where}: unexpected data files {extra} in {folder}.")


def _running_stats(x: torch.Tensor) -> dict[str, torch.Tensor]:
    x = x.reshape(x.shape[0], -1).double()
    return {"min": x.min(0).values, "max": x.max(0).values, "sum": x.sum(0), "sumsq": (x * x).sum(0), "count": torch.tensor(x.shape[0])}


def _merge_stats(a: dict | None, b: dict) -> dict:
    if a is None:
        return b
    return {
        "min": torch.minimum(a["min"], b["min"]),
        "max": torch.maximum(a["max"], b["max"]),
        "sum": a["sum"] + b["sum"],
        "sumsq": a["sumsq"] + b["sumsq"],
        "count": a["count"] + b["count"],
    }


def _finish_stats(s: dict) -> dict[str, list[float]]:
    n = float(s["count"])
    mean = s["sum"] / n
    var = (s["sumsq"] / n - mean * mean).clamp_min(0.0)
    return {"min": s["min"].tolist(), "max": s["max"].tolist(), "mean": mean.tolist(), "std": var.sqrt().tolist(), "count": int(n)}


def _episode_frames(
    episode: Mapping[NestedKey, torch.Tensor],
    *,
    episode_index: int,
    task_index: int,
    name: str,
    source_index: int = 0,
    source_episode: int | None = None,
    chunk_size: int | None,
    pad: str,
    pad_action_dim: int | None,
    source: str,
) -> TensorDict:
    """Turn one episode's mapped arrays into the frame layout.

    ``name`` says where the episode comes from (file, episode / demo) in error
    messages.
    """
    if ACTION_KEY not in episode:
        raise KeyError(f"{source}: {name} has no {ACTION_KEY!r} entry; got {list(episode)}.")
    lengths = {key_to_str(k): int(v.shape[0]) for k, v in episode.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{source}: {name} has entries of different lengths: {lengths}.")
    t = next(iter(lengths.values()))
    if t == 0:
        raise ValueError(f"{source}: {name} is empty (0 frames).")
    td = TensorDict({}, batch_size=[t])
    for key, value in episode.items():
        if torch.is_floating_point(value):
            value = value.float()
            if not torch.isfinite(value).all():
                raise ValueError(f"{source}: {name}, key {key!r} contains NaN or inf.")
        td.set(key, value)
    action = td.get(ACTION_KEY)
    if action.ndim != 2:
        raise ValueError(f"{source}: actions must be [T, A], got shape {tuple(action.shape)} in {name}.")
    a = action.shape[-1]
    valid = torch.ones(t, a, dtype=torch.bool)
    if pad_action_dim is not None:
        if pad_action_dim < a:
            raise ValueError(f"{source}: pad_action_dim={pad_action_dim} is smaller than the action dim {a}.")
        extra = pad_action_dim - a
        action = torch.cat([action, action.new_zeros(t, extra)], -1)
        valid = torch.cat([valid, torch.zeros(t, extra, dtype=torch.bool)], -1)
        td.set(ACTION_KEY, action)
    td.set(ACTION_DIM_MASK_KEY, valid)
    if chunk_size is not None:
        chunk, is_pad = action_chunks(action, chunk_size, pad=pad)
        td.set(ACTION_CHUNK_KEY, chunk)
        td.set(ACTION_IS_PAD_KEY, is_pad)
    td.set(EPISODE_KEY, torch.full((t,), episode_index, dtype=torch.long))
    td.set(FRAME_KEY, torch.arange(t))
    td.set(TASK_INDEX_KEY, torch.full((t,), task_index, dtype=torch.long))
    td.set(SOURCE_KEY, torch.full((t,), source_index, dtype=torch.long))
    td.set(SOURCE_EPISODE_KEY, torch.full((t,), episode_index if source_episode is None else source_episode, dtype=torch.long))
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[-1] = True
    td.set(DONE_KEY, done)
    return td


def build_frame_dataset(
    episodes: Iterable[tuple],
    *,
    total_frames: int,
    out_dir: str | os.PathLike,
    tasks: Sequence[str],
    fingerprint: str,
    info: Mapping[str, Any] | None = None,
    chunk_size: int | None = 16,
    pad: str = "repeat",
    pad_action_dim: int | None = None,
    stats_keys: Sequence[NestedKey] | None = None,
    progress: bool = False,
    source: str = "dataset",
    sources: Sequence[Mapping[str, Any]] | None = None,
) -> "FrameDataset":
    """Write episodes into a memory-mapped :class:`FrameDataset` folder.

    The frames are written into ``out_dir/frames.tmp`` and the folder is
    renamed, and the JSON sidecar written, only once every episode is in: an
    interrupted conversion never leaves a folder that looks complete.

    Args:
        episodes: iterable of ``(arrays, task_index)`` or
            ``(arrays, task_index, about)`` where ``arrays`` maps nowwam keys
            to tensors with a leading time dim (images ``uint8 [T, 3, H, W]``;
            they must include ``"action"``) and ``about`` is a dict with any of
            ``"name"`` (where the episode comes from, for error messages, e.g.
            ``"episode 2 (data/chunk-000/episode_000002.parquet)"``),
            ``"source"`` (index into ``sources``) and ``"source_episode"``
            (the episode's own index in its source).
        total_frames: the sum of the episode lengths (used to pre-allocate).
        out_dir: destination folder.
        tasks: the task table (instruction strings) indexed by ``task_index``.
        fingerprint: the source fingerprint recorded in the sidecar.
        info: extra JSON-serialisable metadata (fps, source stats, ...).
        chunk_size: action-chunk length; ``None`` skips the chunk.
        pad: chunk padding at episode ends, ``"repeat"`` or ``"zero"``.
        pad_action_dim: zero-pad actions to this many dims, marking the extra
            dims invalid in ``"action_dim_is_valid"``.
        stats_keys: keys whose per-dim min/max/mean/std are recorded.
            Defaults to every floating-point key except the chunk.
        progress: show a tqdm bar.
        source: a name for error messages.
        sources: one JSON-serialisable description per source of a
            multi-source conversion (recorded in the sidecar).

    Returns:
        the opened :class:`FrameDataset`.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f"{_DATA_DIR}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    meta_path = out_dir / _META_NAME
    if meta_path.exists():
        meta_path.unlink()
    data: TensorDictBase | None = None
    cursor = 0
    stats: dict[str, dict | None] = {}
    episode_rows = []
    it: Iterable = episodes
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(episodes, desc=f"converting {source}", unit="episode")
    for ep_idx, item in enumerate(it):
        arrays, task_index = item[0], item[1]
        about = dict(item[2]) if len(item) > 2 else {}
        name = about.get("name", f"episode {ep_idx}")
        if not 0 <= int(task_index) < len(tasks):
            raise ValueError(f"{source}: {name} has task_index {task_index} outside the task table of size {len(tasks)}.")
        td = _episode_frames(
            arrays, episode_index=ep_idx, task_index=int(task_index), chunk_size=chunk_size,
            pad=pad, pad_action_dim=pad_action_dim, source=source, name=name,
            source_index=int(about.get("source", 0)), source_episode=about.get("source_episode"),
        )
        t = td.shape[0]
        if data is None:
            # pre-allocate every key from the first episode's shapes and dtypes
            data = td[0].expand(total_frames).memmap_like(tmp)
            if stats_keys is None:
                stats_keys = [
                    k for k, v in td.items(True, True)
                    if torch.is_floating_point(v) and k != ACTION_CHUNK_KEY
                ]
            stats = {key_to_str(k): None for k in stats_keys}
        if cursor + t > total_frames:
            raise ValueError(f"{source}: episodes hold more frames than the declared total of {total_frames}.")
        for key, value in td.items(True, True):
            if key not in data.keys(True, True):
                raise KeyError(f"{source}: {name} has key {key!r} that the first episode lacks.")
            target = data.get(key)
            if value.shape[1:] != target.shape[1:] or value.dtype != target.dtype:
                raise ValueError(
                    f"{source}: {name}, key {key!r} has shape {tuple(value.shape[1:])} / {value.dtype}, "
                    f"but the first episode had {tuple(target.shape[1:])} / {target.dtype}."
                )
        missing = set(data.keys(True, True)) - set(td.keys(True, True))
        if missing:
            raise KeyError(f"{source}: {name} lacks keys {sorted(map(str, missing))}.")
        data[cursor : cursor + t] = td
        for name in stats:
            stats[name] = _merge_stats(stats[name], _running_stats(td.get(_str_to_key(name))))
        episode_rows.append({"episode": ep_idx, "start": cursor, "length": t, "task_index": int(task_index),
                             "source": int(about.get("source", 0)),
                             "source_episode": int(about.get("source_episode", ep_idx)), "name": name})
        cursor += t
    if data is None:
        raise ValueError(f"{source}: no episodes to convert.")
    if cursor != total_frames:
        raise ValueError(f"{source}: episodes hold {cursor} frames but {total_frames} were declared.")
    del data
    final = out_dir / _DATA_DIR
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    meta = {
        "format_version": _FORMAT_VERSION,
        "fingerprint": fingerprint,
        "source": source,
        "tasks": list(tasks),
        "episodes": episode_rows,
        "num_frames": total_frames,
        "chunk_size": chunk_size,
        "pad": pad,
        "pad_action_dim": pad_action_dim,
        "stats": {k: _finish_stats(v) for k, v in stats.items()},
        "files": memmap_file_sizes(final),
        "info": dict(info or {}),
        "sources": [dict(x) for x in (sources or [])],
    }
    tmp_meta = meta_path.with_suffix(".json.tmp")
    tmp_meta.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_meta, meta_path)
    return FrameDataset(out_dir)


class TaskToInstruction(Transform):
    """Write each frame's instruction string, looked up from its task index.

    Args:
        tasks: the task table.
        in_key: the task-index key. Defaults to ``"task_index"``.
        out_key: where the strings go. Defaults to ``"language_instruction"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = TaskToInstruction(["pick", "place"])
        >>> list(t(TensorDict({"task_index": torch.tensor([1, 0])}, [2]))["language_instruction"])
        ['place', 'pick']
    """

    def __init__(self, tasks: Sequence[str], in_key: NestedKey = TASK_INDEX_KEY, out_key: NestedKey = INSTRUCTION_KEY) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.tasks = list(tasks)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.in_keys[0], None)
        if index is None:
            raise KeyError(f"TaskToInstruction: missing {self.in_keys[0]!r} in the batch.")
        flat = index.reshape(-1).tolist()
        bad = [i for i in flat if not 0 <= i < len(self.tasks)]
        if bad:
            raise IndexError(f"TaskToInstruction: task indices {bad[:5]} outside the table of {len(self.tasks)} tasks.")
        strings = [self.tasks[i] for i in flat]
        stack = NonTensorStack.from_list(strings)
        if index.ndim > 1:
            stack = stack.reshape(index.shape)
        tensordict.set(self.out_keys[0], stack)
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class FrameDataset:
    """A converted dataset folder: memory-mapped frames plus metadata.

    Use the readers (:func:`nowwam.data.load_lerobot`,
    :func:`nowwam.data.load_libero_hdf5`) to create one; this class only
    opens an existing folder.

    Args:
        path: the folder written by :func:`build_frame_dataset`.

    Attributes:
        data: the memory-mapped ``[N]`` TensorDict (reading indexes the file).
        tasks: the task table.
        stats: per-key ``{"min", "max", "mean", "std", "count"}`` lists,
            keyed by the dotted key name (``"observation.state"``).
        fingerprint: source fingerprint (used by :mod:`nowwam.data.cache`).
        episodes: ``[{"episode", "start", "length", "task_index", "source",
            "source_episode", "name"}, ...]`` (conversions written before the
            multi-source reader lack the last three).
        sources: one description per source (``{"kind", "path", "gripper", ...}``).
        info: reader-specific metadata (fps, source statistics, ...).

    Examples:
        >>> import tempfile, torch
        >>> ep = {"action": torch.randn(5, 2), ("observation", "state"): torch.randn(5, 3)}
        >>> ds = build_frame_dataset([(ep, 0), (ep, 0)], total_frames=10, out_dir=tempfile.mkdtemp(),
        ...                          tasks=["pick"], fingerprint="x", chunk_size=4)
        >>> len(ds), ds.data["vla_action", "chunk"].shape
        (10, torch.Size([10, 4, 2]))
        >>> rb = ds.replay_buffer(batch_size=3)
        >>> list(rb.sample()["language_instruction"])
        ['pick', 'pick', 'pick']
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        meta_path = self.path / _META_NAME
        if not meta_path.is_file():
            raise FileNotFoundError(
                f"FrameDataset: {meta_path} not found; {self.path} is not a converted dataset "
                "(or its conversion was interrupted)."
            )
        try:
            self.meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetMismatchError(f"FrameDataset: corrupted metadata file {meta_path}: {err}.") from err
        if self.meta.get("format_version") != _FORMAT_VERSION:
            raise DatasetMismatchError(
                f"FrameDataset: {meta_path} has format_version {self.meta.get('format_version')}, "
                f"expected {_FORMAT_VERSION}; re-convert the dataset."
            )
        verify_memmap(self.path / _DATA_DIR, self.meta.get("files", {}), f"FrameDataset {self.path}")
        try:
            self.data = TensorDict.load_memmap(self.path / _DATA_DIR)
        except Exception as err:
            raise DatasetMismatchError(f"FrameDataset: cannot load {self.path / _DATA_DIR} (damaged?): {type(err).__name__}: {err}") from err
        if self.data.shape[0] != self.meta["num_frames"]:
            raise DatasetMismatchError(
                f"FrameDataset: {self.path / _DATA_DIR} holds {self.data.shape[0]} frames but "
                f"{meta_path} declares {self.meta['num_frames']}."
            )
        self.tasks: list[str] = self.meta["tasks"]
        self.stats: dict[str, dict[str, list[float]]] = self.meta["stats"]
        self.fingerprint: str = self.meta["fingerprint"]
        self.episodes: list[dict] = self.meta["episodes"]
        self.info: dict = self.meta["info"]
        self.sources: list[dict] = self.meta.get("sources", [])

    def __len__(self) -> int:
        return self.data.shape[0]

    def update_meta(self, *, info: Mapping[str, Any] | None = None, sources: Sequence[Mapping[str, Any]] | None = None) -> None:
        """Merge ``info`` into the sidecar's ``info`` and/or replace ``sources``, atomically.

        For facts known only once the frames are written (e.g. the gripper
        convention inferred from the converted actions); the frames are
        untouched.
        """
        meta_path = self.path / _META_NAME
        meta = json.loads(meta_path.read_text())
        if info is not None:
            meta["info"].update(info)
        if sources is not None:
            meta["sources"] = [dict(x) for x in sources]
        tmp = meta_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(meta, indent=1))
        os.replace(tmp, meta_path)
        self.meta, self.info, self.sources = meta, meta["info"], meta["sources"]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(path={str(self.path)!r}, frames={len(self)}, "
            f"episodes={len(self.episodes)}, tasks={len(self.tasks)}, keys={sorted(map(key_to_str, self.data.keys(True, True)))})"
        )

    def episode(self, index: int) -> TensorDictBase:
        """The frames of episode ``index`` (a memory-mapped view)."""
        row = self.episodes[index]
        return self.data[row["start"] : row["start"] + row["length"]]

    def replay_buffer(
        self,
        batch_size: int | None = None,
        *,
        slice_len: int | None = None,
        num_slices: int | None = None,
        strict_length: bool = True,
        sampler: Sampler | None = None,
        transform: Transform | Callable | None = None,
        keys: Sequence[NestedKey] | None = None,
        extra: TensorDictBase | None = None,
        attach_instruction: bool = True,
        prefetch: int | None = None,
    ) -> TensorDictReplayBuffer:
        """A read-only replay buffer over the memory-mapped frames.

        Args:
            batch_size: default sample size.
            slice_len / num_slices: if given, a
                :class:`~torchrl.data.SliceSampler` over ``"episode"`` returns
                contiguous in-episode slices (flat ``[batch]`` layout).
            strict_length: passed to the slice sampler. ``True`` (TorchRL's
                default) samples only episodes of at least ``slice_len``
                frames, so every batch has exactly ``batch_size`` frames;
                ``False`` also samples shorter episodes, and a batch may then
                come back smaller.
            sampler: a custom sampler (overrides the two above). Defaults to
                uniform frame sampling with replacement.
            transform: applied to every sampled batch, after the instruction
                lookup (e.g. normalisation and augmentation).
            keys: only store these keys (e.g. leave raw images out once latents
                are cached); the bookkeeping keys are always kept.
            extra: a ``[N]`` TensorDict merged into storage (e.g. a memmapped
                latent cache from :mod:`nowwam.data.cache`).
            attach_instruction: add the ``"language_instruction"`` strings.
            prefetch: number of batches to prefetch in a background thread.
        """
        data = self.data
        if keys is not None:
            always = [k for k in (EPISODE_KEY, FRAME_KEY, TASK_INDEX_KEY, SOURCE_KEY, SOURCE_EPISODE_KEY, DONE_KEY) if k in data.keys(True, True)]
            missing = [k for k in keys if k not in data.keys(True, True)]
            if missing:
                raise KeyError(f"FrameDataset.replay_buffer: keys {missing} not in {self.path}; available: {sorted(map(str, data.keys(True, True)))}.")
            data = data.select(*keys, *[k for k in always if k not in keys])
        if extra is not None:
            if extra.shape[:1] != data.shape:
                raise ValueError(f"FrameDataset.replay_buffer: extra has batch shape {tuple(extra.shape)}, expected ({len(self)},).")
            data = data.clone(False).update(extra)
        if sampler is None:
            if slice_len is not None or num_slices is not None:
                sampler = SliceSampler(slice_len=slice_len, num_slices=num_slices, traj_key=EPISODE_KEY, strict_length=strict_length)
            else:
                sampler = RandomSampler()
        transforms = []
        if attach_instruction:
            transforms.append(TaskToInstruction(self.tasks))
        if transform is not None:
            transforms.append(transform)
        return TensorDictReplayBuffer(
            storage=TensorStorage(data),
            sampler=sampler,
            writer=ImmutableDatasetWriter(),
            batch_size=batch_size,
            transform=Compose(*transforms) if transforms else None,
            prefetch=prefetch,
        )

    @staticmethod
    def check_existing(out_dir: str | os.PathLike, fingerprint: str) -> "FrameDataset | None":
        """Open ``out_dir`` if it is a complete conversion of ``fingerprint``.

        Returns ``None`` when nothing (complete) is there, or a conversion
        written by an older nowwam (older ``format_version``); raises
        :class:`DatasetMismatchError` naming both fingerprints when a
        complete conversion of a *different* source or with different options
        is found (pass ``overwrite=True`` to the reader to replace it).
        """
        meta_path = Path(out_dir) / _META_NAME
        if not meta_path.is_file():
            return None
        try:
            version = json.loads(meta_path.read_text()).get("format_version")
        except json.JSONDecodeError:
            version = None
        if isinstance(version, int) and version < _FORMAT_VERSION:
            # a conversion by an older nowwam: ours to replace (it holds no user data)
            return None
        ds = FrameDataset(out_dir)
        if ds.fingerprint != fingerprint:
            raise DatasetMismatchError(
                f"{out_dir} holds a conversion with fingerprint {ds.fingerprint} (source {ds.meta.get('source')!r}, "
                f"chunk_size={ds.meta.get('chunk_size')}, pad={ds.meta.get('pad')!r}), but the requested source and "
                f"options fingerprint to {fingerprint}: the source files or the read options changed. "
                "Pass overwrite=True to re-convert, or choose another out_dir."
            )
        return ds
