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

The folder is written by :mod:`nowwam.data.frame_writer`; the checks of its
memory-mapped files live in :mod:`nowwam.data.memmap_storage` and the source
fingerprint in :mod:`nowwam.data.fingerprint`.
"""
from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import NonTensorStack, TensorDictBase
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

from nowwam.data.fingerprint import files_fingerprint
from nowwam.data.memmap_storage import (
    DatasetMismatchError,
    key_to_str,
    load_memmap_checked,
    memmap_file_sizes,
    verify_memmap,
)
from nowwam.keys import INSTRUCTION_KEY
from nowwam.safe_write import atomic_write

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
    "files_fingerprint",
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
        path: the folder written by :func:`~nowwam.data.frame_writer.build_frame_dataset`.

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
        >>> from nowwam.data import build_frame_dataset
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
        self.data = load_memmap_checked(self.path / _DATA_DIR, f"FrameDataset {self.path}")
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
        atomic_write(meta_path, json.dumps(meta, indent=1), root=self.path)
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

