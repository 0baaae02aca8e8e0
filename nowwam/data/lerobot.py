"""Read local LeRobot datasets (v2.x and v3.0) offline into a :class:`~nowwam.data.FrameDataset`.

Both on-disk layouts are described in :mod:`nowwam.data.lerobot_meta`. Each
parquet row is one frame: numeric features as lists, ``image`` features as a
``{"bytes", "path"}`` struct of PNG/JPEG bytes (or only a path, relative to
the dataset root), plus ``timestamp``, ``frame_index``, ``episode_index``,
``index`` and ``task_index``; ``video`` features live in mp4 files.

The reader sorts an episode's rows by ``frame_index`` and checks the
bookkeeping: every row carries the episode's ``episode_index``, the frame
indices are exactly ``0 .. length - 1`` and, in v3.0, the global ``index``
values are the episode's ``dataset_from_index .. dataset_to_index - 1``.

Why not :class:`torchrl.data.datasets.LeRobotExperienceReplay`: in torchrl
0.15 it reads the on-disk format only through ``huggingface_hub.snapshot_download``
(a hub repo id, no local folder) plus the ``datasets`` package, and decodes
video only with ``torchcodec``, which has no build for this torch. So
:func:`load_lerobot` reads the files with ``pyarrow`` / Pillow / PyAV and
writes a memory-mapped :class:`~nowwam.data.FrameDataset`, whose replay
buffer has the same TorchRL sampling (``SliceSampler`` over episodes).
:class:`~nowwam.data.LeRobotWriter` writes the v2.x layout.
"""
from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.utils import NestedKey

from nowwam.data.convert import SourcePlan, convert_sources
from nowwam.data.dataset import FrameDataset, key_to_str
from nowwam.data.layouts import PHYSICAL_INTELLIGENCE_LAYOUT, layout_for_features, parse_key_map
from nowwam.data.lerobot_meta import EpisodeRef, LeRobotFormatError, LeRobotMeta, _pq
from nowwam.data.lerobot_writer import LeRobotWriter
from nowwam.data.video import decode_video_at
from nowwam.keys import ACTION_KEY

__all__ = [
    "LIBERO_LEROBOT_KEY_MAP",
    "LeRobotWriter",
    "LeRobotFormatError",
    "lerobot_plan",
    "load_lerobot",
    "read_lerobot_episode",
]

#: LeRobot feature name -> nowwam key for the LIBERO LeRobot datasets
#: (the physical-intelligence layout, see :mod:`nowwam.data.layouts`).
LIBERO_LEROBOT_KEY_MAP: dict[str, NestedKey] = dict(PHYSICAL_INTELLIGENCE_LAYOUT)


def _decode_image(value: Any, where: str, root: Path) -> np.ndarray:
    from PIL import Image

    if isinstance(value, dict):
        data = value.get("bytes")
        if data is None and value.get("path"):
            # LeRobot / HF ``datasets`` image paths are relative to the dataset, not the working directory
            path = Path(value["path"])
            path = path if path.is_absolute() else root / path
            if not path.is_file():
                raise FileNotFoundError(f"LeRobot dataset: image file {path} (at {where}) not found.")
            data = path.read_bytes()
    else:
        data = value
    if data is None:
        raise LeRobotFormatError(f"LeRobot dataset: empty image at {where}.")
    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"))
    except Exception as err:
        raise LeRobotFormatError(f"LeRobot dataset: cannot decode image at {where}: {type(err).__name__}: {err}") from err


def _stack_frames(frames: list[np.ndarray], feature: str, where: str, shape: tuple[int, ...]) -> np.ndarray:
    """Stack decoded frames, naming the first one whose size differs."""
    want = tuple(shape) if len(shape) == 3 and shape[-1] == 3 else (
        (shape[1], shape[2], shape[0]) if len(shape) == 3 else frames[0].shape)
    for row, f in enumerate(frames):
        if f.shape != want:
            raise LeRobotFormatError(f"LeRobot dataset: {feature!r} at {where} row {row} is {f.shape[1]}x{f.shape[0]} "
                                     f"(shape {f.shape}), the episode's frames are {want} (meta/info.json {list(shape)}).")
    return np.stack(frames)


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


def _read_table(meta: LeRobotMeta, path: Path):
    """Read a data parquet file, keeping the last one (v3.0 files hold many consecutive episodes)."""
    cache = meta.table_cache
    if path in cache:
        return cache[path]
    _, pq = _pq()
    if not path.is_file():
        raise FileNotFoundError(f"LeRobot dataset: parquet file {path} not found.")
    try:
        table = pq.read_table(path)
    except Exception as err:
        raise LeRobotFormatError(f"LeRobot dataset: cannot read parquet file {path}: {type(err).__name__}: {err}") from err
    cache.clear()
    cache[path] = table
    return table


def _episode_rows(meta: LeRobotMeta, ref: EpisodeRef, name: str):
    """The episode's rows, sorted by ``frame_index``, with the bookkeeping checked."""
    table = _read_table(meta, ref.data_file)
    cols = table.column_names
    if "episode_index" in cols:
        ep = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False))
        if ref.index_range is None:  # v2.x: the whole file is the episode
            wrong = sorted(set(ep.tolist()) - {ref.index})
            if wrong:
                raise LeRobotFormatError(f"LeRobot dataset: {name}: rows carry episode_index {wrong[:5]}, "
                                         f"but the file holds episode {ref.index}.")
        else:
            table = table.filter(ep == ref.index)
    elif ref.index_range is not None:
        if "index" not in cols:
            raise LeRobotFormatError(f"LeRobot dataset: {ref.data_file} has neither 'episode_index' nor 'index' columns.")
        idx = np.asarray(table.column("index").to_numpy(zero_copy_only=False))
        table = table.filter((idx >= ref.index_range[0]) & (idx < ref.index_range[1]))
    if table.num_rows != ref.length:
        raise LeRobotFormatError(f"LeRobot dataset: {name} has {table.num_rows} rows but meta/ says episode "
                                 f"{ref.index} has length {ref.length}.")
    if "frame_index" in cols:
        frame = np.asarray(table.column("frame_index").to_numpy(zero_copy_only=False))
        order = np.argsort(frame, kind="stable")
        if not np.array_equal(frame[order], np.arange(ref.length)):
            dup = sorted({int(x) for x in frame if (frame == x).sum() > 1})
            raise LeRobotFormatError(f"LeRobot dataset: {name}: frame_index is not 0..{ref.length - 1} "
                                     f"(duplicates {dup[:5]}, range {int(frame.min())}..{int(frame.max())}).")
        if not np.array_equal(order, np.arange(ref.length)):
            table = table.take(order)
    if ref.index_range is not None and "index" in cols:
        idx = np.asarray(table.column("index").to_numpy(zero_copy_only=False))
        if not np.array_equal(idx, np.arange(*ref.index_range)):
            raise LeRobotFormatError(f"LeRobot dataset: {name}: the rows' index column is {int(idx.min())}..{int(idx.max())}, "
                                     f"meta/episodes says dataset_from_index..to_index = {ref.index_range[0]}..{ref.index_range[1]}.")
    return table


def read_lerobot_episode(
    root: str | os.PathLike,
    episode_index: int,
    *,
    key_map: Mapping[str, NestedKey] = LIBERO_LEROBOT_KEY_MAP,
    _meta: LeRobotMeta | None = None,
) -> tuple[dict[NestedKey, torch.Tensor], int]:
    """Read one episode of a LeRobot v2.x or v3.0 dataset into nowwam keys.

    Args:
        root: dataset folder (holding ``meta/`` and ``data/``).
        episode_index: the episode's ``episode_index``.
        key_map: LeRobot feature name -> nowwam key. Only mapped features are
            read. Images (``image`` or ``video`` features) come back as
            ``uint8 [T, 3, H, W]``; numeric features keep their stored shape.

    Returns:
        ``(arrays, task_index)``, rows in ``frame_index`` order.

    Raises:
        LeRobotFormatError: naming the episode and its file, for an empty
            episode, a frame of another size, wrong bookkeeping columns, ...
    """
    root = Path(root)
    meta = _meta or LeRobotMeta(root)
    if episode_index not in meta.episodes:
        raise KeyError(f"LeRobot dataset {root}: episode {episode_index} not in meta/.")
    ref = meta.episodes[episode_index]
    name = ref.describe(root)
    missing = [f for f in key_map if f not in meta.features]
    if missing:
        raise KeyError(f"LeRobot dataset {root}: features {missing} of the key map are not in meta/info.json; available: {sorted(meta.features)}.")
    if ref.length == 0:
        raise LeRobotFormatError(f"LeRobot dataset: {name} is empty (length 0); leave it out with episodes=[...].")
    table = _episode_rows(meta, ref, name)
    has_video = any(meta.features[f].get("dtype") == "video" for f in key_map)
    needed = [f for f in key_map if meta.features[f].get("dtype") != "video"] + ["task_index"] + (["timestamp"] if has_video else [])
    absent = [c for c in needed if c not in table.column_names]
    if absent:
        raise LeRobotFormatError(f"LeRobot dataset: {name} lacks columns {absent}; it has {table.column_names}.")
    out: dict[NestedKey, torch.Tensor] = {}
    for feature, key in key_map.items():
        spec = meta.features[feature]
        dtype = spec.get("dtype")
        shape = tuple(spec.get("shape", ()))
        if dtype == "video":
            vpath, start = ref.videos[feature]
            ts = np.asarray(table.column("timestamp").to_numpy(zero_copy_only=False), dtype=np.float64)
            end, nxt = ref.video_ends.get(feature), ref.video_next.get(feature)
            last, half = start + ts.max(), 0.5 / meta.fps
            # to_timestamp is exclusive as LeRobot writes it, inclusive as other tools do: a last frame up to half
            # a frame past it is the episode's own, unless the next episode of the same mp4 starts there
            if end is not None and last > end + half:
                raise LeRobotFormatError(f"LeRobot dataset: {name}: timestamps reach {last:.3f} s of {vpath}, "
                                         f"past the episode's videos/{feature}/to_timestamp {end:.3f} s.")
            if nxt is not None and last > nxt - half:
                raise LeRobotFormatError(f"LeRobot dataset: {name}: timestamps reach {last:.3f} s of {vpath}, where the "
                                         f"next episode's frames start (its videos/{feature}/from_timestamp {nxt:.3f} s).")
            try:
                frames = decode_video_at(vpath, start + ts, meta.fps, where=f"{name}, feature {feature!r}")
            except ValueError as err:
                raise LeRobotFormatError(f"LeRobot dataset: {err}") from err
            value = torch.from_numpy(_stack_frames(list(frames), feature, str(vpath), shape))
        elif dtype == "image":
            col = table.column(feature).to_pylist()
            decoded = [_decode_image(v, f"{name} row {i} column {feature!r}", root) for i, v in enumerate(col)]
            value = torch.from_numpy(_stack_frames(decoded, feature, name, shape))
        else:
            value = _column_to_tensor(table.column(feature), feature, name)
            if shape and tuple(value.shape[1:]) != shape and not (shape == (1,) and value.ndim == 1):
                raise LeRobotFormatError(f"LeRobot dataset: column {feature!r} of {name} has per-frame shape {tuple(value.shape[1:])}, meta/info.json says {shape}.")
        if dtype in ("image", "video"):
            value = value.permute(0, 3, 1, 2).contiguous()
        if key in out:
            raise ValueError(f"LeRobot key map sends two features to {key!r}.")
        out[key] = value
    task_col = table.column("task_index").to_numpy(zero_copy_only=False)
    if len(set(task_col.tolist())) != 1:
        # nowwam keys tasks per episode; LIBERO episodes carry a single task
        raise LeRobotFormatError(f"LeRobot dataset: {name} mixes task indices {sorted(set(task_col.tolist()))}.")
    return out, int(task_col[0])


def lerobot_plan(
    root: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] = LIBERO_LEROBOT_KEY_MAP,
    episodes: Sequence[int] | None = None,
    gripper: str | None = None,
) -> SourcePlan:
    """Describe a local LeRobot dataset for :func:`~nowwam.data.convert.convert_sources` (reads only ``meta/``)."""
    root = Path(root)
    meta = LeRobotMeta(root)
    if ACTION_KEY not in key_map.values():
        raise ValueError(f"load_lerobot: the key map must send a feature to {ACTION_KEY!r}; got {dict(key_map)}.")
    missing = [f for f in key_map if f not in meta.features]
    if missing:
        raise KeyError(f"load_lerobot: features {missing} of the key map are not in {root / 'meta' / 'info.json'}; "
                       f"available: {sorted(meta.features)}.")
    known = list(meta.episodes)
    chosen = known if episodes is None else [int(e) for e in episodes]
    unknown = sorted(set(chosen) - set(known))
    if unknown:
        raise KeyError(f"load_lerobot: episodes {unknown[:10]} not in the episode metadata of {root / 'meta'}.")
    files = list(meta.meta_files)
    for e in chosen:
        ref = meta.episodes[e]
        files.append(ref.data_file)
        files += [ref.videos[f][0] for f in key_map if meta.features[f].get("dtype") == "video"]
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"load_lerobot: {f} not found (needed by the episodes asked for).")
    # dense task table in task_index order (indices may have gaps)
    task_ids = sorted(meta.tasks)
    remap = {t: i for i, t in enumerate(task_ids)}

    def _read(skip: int = 0):
        for e in chosen[skip:]:
            arrays, task = read_lerobot_episode(root, e, key_map=key_map, _meta=meta)
            if task not in remap:
                raise LeRobotFormatError(f"load_lerobot: {meta.episodes[e].describe(root)} has task_index {task}, "
                                         f"not in the task table of {root / 'meta'}.")
            yield arrays, remap[task]

    key_map_str = {k: key_to_str(v) for k, v in key_map.items()}
    return SourcePlan(
        kind="lerobot", path=str(root), root=root, files=files,
        options={"reader": "lerobot", "version": meta.version, "key_map": key_map_str, "episodes": chosen},
        tasks=[meta.tasks[t] for t in task_ids],
        episodes=[(meta.episodes[e].describe(root), e, meta.episodes[e].length) for e in chosen],
        read=_read,
        info={"fps": meta.fps, "codebase_version": meta.version, "source_root": str(root), "source_stats": meta.stats,
              "key_map": key_map_str},
        gripper=gripper,
    )


def load_lerobot(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] | str | None = None,
    episodes: Sequence[int] | None = None,
    chunk_size: int | None = 16,
    pad: str = "repeat",
    pad_action_dim: int | None = None,
    gripper: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    image_size: int | Sequence[int] | None = None,
    pad_state_dim: int | None = None,
) -> FrameDataset:
    """Convert a local LeRobot v2.x or v3.0 dataset into a memory-mapped :class:`FrameDataset`.

    The conversion runs once: a second call with the same source files and
    options reopens ``out_dir`` without reading the source again (see
    :func:`~nowwam.data.fingerprint.files_fingerprint` for exactly what is
    checked). Several datasets at once: :func:`nowwam.data.load_datasets`.

    Args:
        root: the LeRobot dataset folder (absolute or relative).
        out_dir: where the converted frames go.
        key_map: LeRobot feature name -> nowwam key (only mapped features are
            read; must map something to ``"action"``), or a layout name. See
            :mod:`nowwam.data.layouts` for the common layouts. Default: the
            layout ``meta/info.json``'s feature names match
            (:func:`~nowwam.data.layouts.guess_layout`, as
            :func:`~nowwam.data.load_datasets` guesses): LeRobot's own names
            (``observation.images.*``, ``observation.state``, ``action``) or
            the physical-intelligence ones.
        episodes: subset of ``episode_index`` values (default: all); each
            episode keeps its index as ``"source_episode"``.
        chunk_size / pad / pad_action_dim: see
            :func:`~nowwam.data.frame_writer.build_frame_dataset`.
        gripper: the gripper convention (``"pm1"``, ``"unit"``, ``"auto"`` to
            infer it, see :mod:`nowwam.data.gripper`); ``None`` records none.
        overwrite: replace a conversion of another source / other options
            (only the conversion in ``out_dir`` is deleted).
        progress: show a tqdm bar.
        image_size: store the camera frames at this side or ``(H, W)``,
            resized as evaluation resizes (see
            :mod:`nowwam.data.frame_size`); ``None``: the source's size.
        pad_state_dim: zero-pad the state to this many dims, marking the
            padding in ``"state_dim_is_valid"`` (mixed embodiments).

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
    # a broken meta/ is reported by LeRobotMeta (LeRobotFormatError) before any guess
    key_map = parse_key_map(key_map) if key_map is not None else layout_for_features(LeRobotMeta(root).features, str(root))
    plan = lerobot_plan(root, key_map=key_map, episodes=episodes, gripper=gripper)
    return convert_sources([plan], out_dir, chunk_size=chunk_size, pad=pad, pad_action_dim=pad_action_dim,
                           overwrite=overwrite, progress=progress, image_size=image_size,
                           pad_state_dim=pad_state_dim)
