"""Writing episodes into a converted :class:`~nowwam.data.FrameDataset` folder.

:func:`build_frame_dataset` turns each episode's arrays into the frame layout
described in :mod:`nowwam.data.dataset` (chunks, masks, bookkeeping keys),
writes them into one pre-allocated memory-mapped TensorDict and records the
task table, the per-key statistics and the sizes of the data files in the JSON
sidecar; :func:`remove_conversion` deletes such a folder's conversion and
nothing else.
"""
from __future__ import annotations

import itertools
import json
import logging
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from nowwam.data.chunking import action_chunks
from nowwam.data.conversion_progress import (
    ConversionProgress,
    ResumeJournal,
    check_disk_space,
    frame_bytes,
    partial_dir,
)
from nowwam.data.dataset import (
    _DATA_DIR,
    _FORMAT_VERSION,
    _META_NAME,
    DONE_KEY,
    EPISODE_KEY,
    FRAME_KEY,
    SOURCE_EPISODE_KEY,
    SOURCE_KEY,
    TASK_INDEX_KEY,
    FrameDataset,
)
from nowwam.data.memmap_storage import _str_to_key, key_to_str, load_memmap_checked, memmap_file_sizes, verify_memmap
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_DIM_MASK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY, STATE_DIM_MASK_KEY, STATE_KEY
from nowwam.safe_write import atomic_write

__all__ = ["build_frame_dataset", "remove_conversion", "STATE_DIM_MASK_KEY"]

log = logging.getLogger(__name__)



def remove_conversion(out_dir: str | os.PathLike, keep: Sequence[str | os.PathLike] = ()) -> None:
    """Delete a conversion written by :func:`build_frame_dataset`, and nothing else.

    Removes only ``frames/``, the hidden ``.frames.*.tmp/`` and
    ``.frames.<fingerprint>.partial/`` (+ its ``.json`` journal) of an
    interrupted conversion (and ``frames.tmp/`` of older versions) and the
    ``nowwam_dataset.json`` sidecar, so an ``out_dir`` that also holds other
    files (a cache, a user's notes) keeps them. A symlink at one of these names
    is removed, never followed. ``keep`` names leftovers to keep (the partial
    conversion being resumed).

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "notes.txt").write_text("keep me"); (d / "frames").mkdir()
        >>> remove_conversion(d)
        >>> sorted(p.name for p in d.iterdir())
        ['notes.txt']
    """
    out_dir = Path(out_dir)
    for name in (_DATA_DIR, f"{_DATA_DIR}.tmp", _META_NAME, _META_NAME + ".tmp"):
        _remove(out_dir / name)
    kept = {Path(k).name for k in keep}
    for pattern in (f".{_DATA_DIR}.*.tmp", f".{_DATA_DIR}.*.partial", f".{_DATA_DIR}.*.partial.json"):
        for leftover in out_dir.glob(pattern):
            if leftover.name not in kept:
                _remove(leftover)


def _remove(path: Path) -> None:
    """Delete ``path``; a symlink is unlinked, never followed (what it points to stays)."""
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)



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
    pad_state_dim: int | None = None,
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
    if pad_state_dim is not None:
        if STATE_KEY not in td.keys(True, True):
            raise KeyError(f"{source}: pad_state_dim={pad_state_dim} but {name} has no {STATE_KEY!r} entry.")
        state = td.get(STATE_KEY)
        if state.ndim != 2:
            raise ValueError(f"{source}: states must be [T, S] to pad, got shape {tuple(state.shape)} in {name}.")
        s = state.shape[-1]
        if pad_state_dim < s:
            raise ValueError(f"{source}: pad_state_dim={pad_state_dim} is smaller than the state dim {s} of {name}.")
        td.set(STATE_KEY, torch.cat([state, state.new_zeros(t, pad_state_dim - s)], -1))
        td.set(STATE_DIM_MASK_KEY, torch.arange(pad_state_dim).expand(t, pad_state_dim) < s)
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
    pad_state_dim: int | None = None,
    stats_keys: Sequence[NestedKey] | None = None,
    progress: bool = False,
    source: str = "dataset",
    sources: Sequence[Mapping[str, Any]] | None = None,
    resume: bool = True,
) -> "FrameDataset":
    """Write episodes into a memory-mapped :class:`FrameDataset` folder.

    The frames are written into a hidden ``out_dir/.frames.<fingerprint>.partial``
    and the folder is renamed, and the JSON sidecar written (atomically, see
    :func:`~nowwam.safe_write.atomic_write`), only once every episode is in:
    an interrupted conversion never leaves a folder that looks complete. A
    conversion killed half-way resumes at the first episode its journal does
    not list (at most ~5 s of work is redone); the file system's free space is
    checked before the frames are allocated, and progress reports frames/s and
    the time left (:mod:`nowwam.data.conversion_progress`).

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
        pad_state_dim: the same for ``("observation", "state")``, with the
            mask in ``"state_dim_is_valid"`` (:data:`STATE_DIM_MASK_KEY`).
        stats_keys: keys whose per-dim min/max/mean/std are recorded.
            Defaults to every floating-point key except the chunk.
        progress: show a tqdm bar.
        source: a name for error messages.
        sources: one JSON-serialisable description per source of a
            multi-source conversion (recorded in the sidecar).
        resume: continue a partial conversion of the same ``fingerprint``
            left in ``out_dir``. ``episodes`` may be a callable ``skip ->
            iterable`` that starts after the ``skip`` episodes already written
            (so they are not read again); an iterable is read and its first
            ``skip`` items dropped.

    Returns:
        the opened :class:`FrameDataset`.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    partial = partial_dir(out_dir, _DATA_DIR, fingerprint)
    journal_path = partial.with_name(partial.name + ".json")
    journal = ResumeJournal.load(partial, journal_path, fingerprint, total_frames) if resume else None
    # callers hold the conversion's lock, so what an earlier build left is stale -- except the partial
    # conversion of these very sources and options, which is resumed
    remove_conversion(out_dir, keep=[partial, journal_path] if journal is not None else ())
    if journal is None:
        partial.mkdir()  # exclusive: nothing is at this name any more (a planted link was removed, not followed)
        journal = ResumeJournal(partial, journal_path, fingerprint, total_frames)
    else:
        verify_memmap(partial, journal.files, f"the partial conversion {partial}")
        log.info("resuming the conversion in %s after %d episodes (%d of %d frames)", out_dir, len(journal.episodes),
                 journal.cursor, total_frames)
    try:
        return _write_frames(episodes, journal, out_dir, total_frames=total_frames, tasks=tasks,
                             fingerprint=fingerprint, info=info, chunk_size=chunk_size, pad=pad,
                             pad_action_dim=pad_action_dim, pad_state_dim=pad_state_dim, stats_keys=stats_keys,
                             progress=progress, source=source, sources=sources)
    except (KeyboardInterrupt, SystemExit, OSError):
        # interrupted (or out of space): what is in stays for the next call to resume
        if journal.files:
            try:
                journal.write(force=True)
            except OSError as err:  # e.g. the disk is full: the last journal written still holds
                log.warning("could not record the conversion's progress in %s: %s", journal.path, err)
        raise
    except BaseException:
        # bad data: the same episode would fail again, and the source must change -- start afresh next time
        remove_conversion(out_dir)
        raise


def _write_frames(episodes, journal: ResumeJournal, out_dir: Path, *, total_frames: int,
                  tasks: Sequence[str], fingerprint: str, info: Mapping[str, Any] | None, chunk_size: int | None,
                  pad: str, pad_action_dim: int | None, pad_state_dim: int | None,
                  stats_keys: Sequence[NestedKey] | None, progress: bool,
                  source: str, sources: Sequence[Mapping[str, Any]] | None) -> FrameDataset:
    """:func:`build_frame_dataset`'s work: fill the partial folder, rename it to ``frames/``, then write the sidecar."""
    tmp, meta_path = journal.folder, out_dir / _META_NAME
    data: TensorDictBase | None = None
    skip = len(journal.episodes)
    cursor = journal.cursor
    stats: dict[str, dict | None] = dict(journal.stats)
    episode_rows = journal.episodes
    if skip:
        data = load_memmap_checked(tmp, f"the partial conversion {tmp}")  # sizes verified against the journal
        it: Iterable = episodes(skip) if callable(episodes) else itertools.islice(iter(episodes), skip, None)
        # the bytes still to be written: the files are sparse, so only what is written takes space
        check_disk_space(out_dir, sum(journal.files.values()) * (total_frames - cursor) // total_frames, source)
    else:
        it = episodes() if callable(episodes) else episodes
    meter = ConversionProgress(total_frames, cursor, desc=f"converting {source}", bar=progress)
    for ep_idx, item in enumerate(it, start=skip):
        arrays, task_index = item[0], item[1]
        about = dict(item[2]) if len(item) > 2 else {}
        name = about.get("name", f"episode {ep_idx}")
        if not 0 <= int(task_index) < len(tasks):
            raise ValueError(f"{source}: {name} has task_index {task_index} outside the task table of size {len(tasks)}.")
        td = _episode_frames(
            arrays, episode_index=ep_idx, task_index=int(task_index), chunk_size=chunk_size,
            pad=pad, pad_action_dim=pad_action_dim, pad_state_dim=pad_state_dim, source=source, name=name,
            source_index=int(about.get("source", 0)), source_episode=about.get("source_episode"),
        )
        t = td.shape[0]
        if data is None:
            # before any frame is written: room for all of them, from the first episode's bytes per frame
            check_disk_space(out_dir, frame_bytes(td) * total_frames, source)
            # pre-allocate every key from the first episode's shapes and dtypes
            data = td[0].expand(total_frames).memmap_like(tmp)
            journal.files = memmap_file_sizes(tmp)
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
        journal.cursor, journal.stats = cursor, stats
        journal.write()  # every few seconds: a kill loses at most those episodes
        meter.update(t)
    meter.close()
    if data is None:
        raise ValueError(f"{source}: no episodes to convert.")
    if cursor != total_frames:
        raise ValueError(f"{source}: episodes hold {cursor} frames but {total_frames} were declared.")
    del data
    journal.remove()
    final = out_dir / _DATA_DIR
    _remove(final)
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
        "pad_state_dim": pad_state_dim,
        "stats": {k: _finish_stats(v) for k, v in stats.items()},
        "files": memmap_file_sizes(final),
        "info": dict(info or {}),
        "sources": [dict(x) for x in (sources or [])],
    }
    atomic_write(meta_path, json.dumps(meta, indent=1), root=out_dir)
    return FrameDataset(out_dir)
