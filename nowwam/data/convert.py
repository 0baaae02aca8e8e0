"""Convert one or several sources (LeRobot folders, HDF5 file sets) into one :class:`FrameDataset`.

Each reader describes its source as a :class:`SourcePlan` (files to
fingerprint, task table, episode list, and a generator of episode arrays);
:func:`convert_sources` merges the plans:

* the task tables are merged by string (the same instruction in two sources
  is one task), so every frame's ``task_index`` points into one table;
* every frame records its ``"source"`` (the plan's position) and its
  ``"source_episode"`` (the episode's own index in that source);
* the statistics (min / max / mean / std) are over the union;
* camera frames are resized to ``image_size`` while converting (as the
  evaluation environments resize, see :mod:`nowwam.data.frame_size`); the
  stored size is recorded in ``info["frame_size"]`` and a conversion at
  another size is refused by name;
* the gripper convention of each source is declared or inferred
  (:mod:`nowwam.data.gripper`) and recorded in ``info["gripper"]``; sources
  declared in another convention than the first are mapped to it while
  converting, so the stored actions share one convention.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from nowwam.folder_lock import exclusive
from nowwam.data.dataset import _META_NAME, SOURCE_KEY, DatasetMismatchError, FrameDataset
from nowwam.data.fingerprint import files_fingerprint
from nowwam.data.frame_size import frame_size_pair, is_camera_frames, resize_frames
from nowwam.data.frame_writer import build_frame_dataset, remove_conversion
from nowwam.data.gripper import (
    NoGripperConventionError,
    check_gripper_convention,
    convert_gripper,
    infer_gripper_convention,
)
from nowwam.keys import ACTION_KEY

__all__ = ["SourcePlan", "convert_sources", "GRIPPER_AUTO", "GRIPPER_NONE"]

log = logging.getLogger(__name__)

_KIND_NAMES = {"lerobot": "LeRobot dataset", "libero_hdf5": "LIBERO HDF5"}

#: Infer the gripper convention from the stored values.
GRIPPER_AUTO = "auto"
#: The actions have no gripper dim to post-process (non-LIBERO data).
GRIPPER_NONE = "none"


@dataclass
class SourcePlan:
    """What a reader found in one source, before reading any frame.

    Attributes:
        kind: ``"lerobot"`` or ``"libero_hdf5"``.
        path: the source as the user named it (recorded, shown in messages).
        root: the folder the fingerprinted files are relative to.
        files: every file whose content the conversion depends on.
        options: the reader's JSON-serialisable options (fingerprinted).
        tasks: the source's task table (instruction strings).
        episodes: ``(name, source_episode, length)`` per episode, in order;
            ``name`` says where it lives for error messages.
        read: generator of ``(arrays, local_task_index)`` per episode, in
            the order of ``episodes``; ``read(skip)`` starts after the first
            ``skip`` episodes (a resumed conversion).
        info: reader metadata recorded in the converted dataset.
        gripper: ``"pm1"``, ``"unit"``, ``"auto"`` (infer) or ``"none"``.
    """

    kind: str
    path: str
    root: Path
    files: list[Path]
    options: dict[str, Any]
    tasks: list[str]
    episodes: list[tuple[str, int, int]]
    read: Callable[..., Iterator[tuple[Mapping, int]]]
    info: dict[str, Any] = field(default_factory=dict)
    gripper: str | None = None

    def fingerprint(self) -> str:
        return files_fingerprint(self.root, self.files, extra={"kind": self.kind, **self.options})

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "path": self.path, "episodes": len(self.episodes),
                "frames": sum(n for _, _, n in self.episodes), "tasks": list(self.tasks), **self.info}


def _check_gripper(value: str | None) -> str | None:
    if value in (None, GRIPPER_AUTO, GRIPPER_NONE):
        return value
    return check_gripper_convention(value)


def convert_sources(
    plans: Sequence[SourcePlan],
    out_dir: str | os.PathLike,
    *,
    chunk_size: int | None = 16,
    pad: str = "repeat",
    pad_action_dim: int | None = None,
    gripper_index: int = -1,
    overwrite: bool = False,
    progress: bool = True,
    image_size: int | Sequence[int] | None = None,
    pad_state_dim: int | None = None,
) -> FrameDataset:
    """Convert ``plans`` into one memory-mapped dataset at ``out_dir`` (once).

    A second call with the same source files (see
    :func:`~nowwam.data.fingerprint.files_fingerprint` for exactly what is
    checked) and options reopens ``out_dir``; a different source or options
    raise :class:`~nowwam.data.DatasetMismatchError` unless ``overwrite``
    (which deletes only the conversion, see
    :func:`~nowwam.data.frame_writer.remove_conversion`).

    Args:
        plans: the sources, from the readers.
        out_dir: destination folder.
        chunk_size / pad / pad_action_dim: see
            :func:`~nowwam.data.frame_writer.build_frame_dataset`.
        gripper_index: position of the gripper in each source's action
            (before ``pad_action_dim``).
        overwrite: replace a conversion of other sources / options.
        progress: tqdm bar.
        image_size: store every camera frame (``uint8 [T, 3, H, W]``) at this
            side or ``(H, W)``, resized as the evaluation environments resize
            (:func:`~nowwam.data.frame_size.resize_frames`); ``None`` keeps the
            source's size. Recorded in ``info["frame_size"]``; an ``out_dir``
            holding frames at another size raises
            :class:`~nowwam.data.DatasetMismatchError` naming both sizes.
        pad_state_dim: zero-pad the state to this many dims, with the mask
            ``"state_dim_is_valid"`` (the state twin of ``pad_action_dim``).

    Returns:
        the dataset; ``ds.sources`` describes each source (kind, path, gripper
        convention) and ``ds.info["gripper"]`` holds
        ``{"convention", "index", "per_source"}`` when any source has a gripper.
    """
    if not plans:
        raise ValueError("convert_sources: no sources given.")
    grippers = [_check_gripper(p.gripper) for p in plans]
    declared = [g for g in grippers if g not in (None, GRIPPER_AUTO, GRIPPER_NONE)]
    target = declared[0] if declared and len(declared) == len(grippers) else None
    # only a mapping changes the stored frames: declaring a source's own convention does not re-convert it
    mapped_to = target if target is not None and any(g != target for g in grippers) else None
    size = frame_size_pair(image_size)
    options = {"chunk_size": chunk_size, "pad": pad, "pad_action_dim": pad_action_dim, "format": 2}
    if size is not None:  # only when asked, so conversions at the source size keep their fingerprints
        options["image_size"] = list(size)
    if pad_state_dim is not None:
        options["pad_state_dim"] = pad_state_dim
    if mapped_to is not None:
        options.update(gripper_index=gripper_index, gripper_mapped_to=mapped_to)
    if len(plans) == 1:
        p = plans[0]
        fingerprint = files_fingerprint(p.root, p.files, extra={"kind": p.kind, **p.options, **options})
    else:
        h = hashlib.sha256(json.dumps(options, sort_keys=True).encode())
        for p in plans:
            h.update(p.fingerprint().encode())
        fingerprint = h.hexdigest()[:20]
    if not overwrite:
        _check_stored_size(out_dir, size)
        # A finished conversion is read without the lock, so one on read-only storage (or another
        # user's) is reusable; only converting (or recording the gripper) takes the lock, and looks again.
        ds = FrameDataset.check_existing(out_dir, fingerprint)
        if ds is not None and (all(g is None for g in grippers)
                               or ds.info.get("gripper") == _gripper_record(ds, plans, grippers, target, gripper_index)):
            log.info("reusing the conversion in %s (%d frames, fingerprint %s)", out_dir, len(ds), fingerprint)
            return ds
    with exclusive(out_dir, "dataset conversion"):  # torchrun ranks / concurrent runs: one converts, the rest reuse
        if overwrite:
            remove_conversion(out_dir)
        ds = FrameDataset.check_existing(out_dir, fingerprint)
        if ds is None:
            ds = _build(plans, out_dir, fingerprint, grippers, target, chunk_size=chunk_size, pad=pad,
                        pad_action_dim=pad_action_dim, gripper_index=gripper_index, progress=progress, size=size,
                        pad_state_dim=pad_state_dim)
            log.info("converted %s into %s (%d episodes, %d frames)", ", ".join(p.path for p in plans), out_dir,
                     len(ds.episodes), len(ds))
        else:
            log.info("reusing the conversion in %s (%d frames, fingerprint %s)", out_dir, len(ds), fingerprint)
        if any(g is not None for g in grippers):
            _record_gripper(ds, plans, grippers, target, gripper_index)
    return ds


def _check_stored_size(out_dir, size: tuple[int, int] | None) -> None:
    """Refuse, by name, an ``out_dir`` whose frames are stored at another size than ``size``."""
    meta_path = Path(out_dir) / _META_NAME
    if not meta_path.is_file():
        return
    try:
        stored = json.loads(meta_path.read_text()).get("info", {}).get("frame_size")
    except (json.JSONDecodeError, AttributeError):
        return  # a corrupted sidecar is reported by FrameDataset itself
    stored = tuple(stored) if stored is not None else None
    if stored != size:
        def _say(s):
            return "the source size" if s is None else f"{s[0]}x{s[1]}"
        raise DatasetMismatchError(
            f"{out_dir} holds frames stored at {_say(stored)}, but this run asks for {_say(size)} (image_size): "
            "pass overwrite=True to re-convert at the new size, or choose another out_dir (e.g. one per size).")


def _build(plans, out_dir, fingerprint, grippers, target, *, chunk_size, pad, pad_action_dim, gripper_index, progress,
           size=None, pad_state_dim=None):
    tasks: list[str] = []
    for p in plans:
        for t in p.tasks:
            if t not in tasks:
                tasks.append(t)
    total = sum(n for p in plans for _, _, n in p.episodes)

    def _episodes(skip: int = 0):
        # a resumed conversion starts after the episodes already written, without reading them again
        for s, plan in enumerate(plans):
            remap = [tasks.index(t) for t in plan.tasks]
            here = min(skip, len(plan.episodes))
            skip -= here
            if here == len(plan.episodes):
                continue
            items = plan.read(here) if here else plan.read()
            for (name, source_episode, _), (arrays, task) in zip(plan.episodes[here:], items, strict=True):
                where = name if len(plans) == 1 else f"{plan.path}: {name}"
                if not 0 <= int(task) < len(remap):
                    raise ValueError(f"{where} has task index {task} outside its source's task table of {len(remap)}.")
                if target is not None and grippers[s] != target:
                    arrays = dict(arrays)
                    action = arrays[ACTION_KEY].float().clone()
                    action[:, gripper_index] = convert_gripper(action[:, gripper_index], grippers[s], target)
                    arrays[ACTION_KEY] = action
                if size is not None:
                    arrays = {k: resize_frames(v, size) if is_camera_frames(v) else v for k, v in arrays.items()}
                yield arrays, remap[int(task)], {"name": where, "source": s, "source_episode": source_episode}

    source = plans[0].path if len(plans) == 1 else f"{len(plans)} sources"
    info: dict[str, Any] = dict(plans[0].info) if len(plans) == 1 else {}
    fps = {p.info.get("fps") for p in plans if p.info.get("fps") is not None}
    if len(fps) == 1:
        info["fps"] = fps.pop()
    info["frame_size"] = list(size) if size is not None else None
    return build_frame_dataset(
        _episodes, total_frames=total, out_dir=out_dir, tasks=tasks, fingerprint=fingerprint, info=info,
        chunk_size=chunk_size, pad=pad, pad_action_dim=pad_action_dim, pad_state_dim=pad_state_dim, progress=progress,
        source=f"{_KIND_NAMES.get(plans[0].kind, plans[0].kind)} {source}" if len(plans) == 1 else source,
        sources=[p.describe() for p in plans],
    )


def _record_gripper(ds: FrameDataset, plans, grippers, target, gripper_index: int) -> None:
    """Declare or infer each source's convention from the converted actions, and write it to the sidecar."""
    record = _gripper_record(ds, plans, grippers, target, gripper_index)
    if ds.info.get("gripper") == record:
        return
    ds.update_meta(info={"gripper": record},
                   sources=[dict(d, gripper=c) for d, c in zip(ds.sources, record["per_source"])])


def _gripper_record(ds: FrameDataset, plans, grippers, target, gripper_index: int) -> dict[str, Any]:
    """``{"convention", "index", "per_source"}``: each source's convention, declared or read off the actions."""
    action = ds.data.get(ACTION_KEY)
    dims = int(ds.data["action_dim_is_valid"][0].sum()) if "action_dim_is_valid" in ds.data.keys() else action.shape[-1]
    index = gripper_index if gripper_index >= 0 else dims + gripper_index
    if not 0 <= index < dims:
        raise ValueError(f"gripper_index {gripper_index} outside the action's {dims} dims.")
    source_of = torch.as_tensor(ds.data.get(SOURCE_KEY)) if SOURCE_KEY in ds.data.keys() else torch.zeros(len(ds), dtype=torch.long)
    values = torch.as_tensor(action[:, index])
    per_source: list[str | None] = []
    ambiguous: list[tuple[int, ValueError]] = []
    for s, (plan, declared) in enumerate(zip(plans, grippers)):
        if declared in (None, GRIPPER_NONE):
            per_source.append(declared)
            continue
        v = values[source_of == s]
        stored = target if target is not None else declared  # what the converted frames hold
        try:
            inferred = infer_gripper_convention(float(v.min()), float(v.max()), where=f"{plan.path} (action dim {index})")
        except NoGripperConventionError as err:
            if declared != GRIPPER_AUTO:
                raise
            # not a LIBERO gripper (an SO-101 set stores degrees): train on it as is, and say so; a LIBERO
            # evaluation refuses a policy without a convention
            log.warning("%s; recording no gripper convention (gripper='auto').", str(err).split("; check")[0])
            per_source.append(GRIPPER_NONE)
            continue
        except ValueError as err:
            if declared != GRIPPER_AUTO and "reads the same" in str(err):
                per_source.append(declared)  # declared, and the values do not contradict it
                continue
            if "reads the same" not in str(err):
                raise
            ambiguous.append((s, err))
            per_source.append(None)
            continue
        if declared != GRIPPER_AUTO and stored != inferred:
            raise ValueError(f"{plan.path}: gripper declared {declared!r} but its values span [{float(v.min()):g}, "
                             f"{float(v.max()):g}], which reads as {inferred!r}; fix the declaration.")
        per_source.append(declared if declared != GRIPPER_AUTO else inferred)
    known = [c for c in per_source if c not in (None, GRIPPER_NONE)]
    for s, err in ambiguous:
        if len(set(known)) != 1:
            raise err
        # a gripper held at 1 throughout reads the same in both conventions: take the other sources' one, loudly
        log.warning("%s; assuming %r like the other sources.", err, known[0])
        per_source[s] = known[0]
    if target is not None:
        convention = target
    elif len(set(known)) > 1:
        listing = ", ".join(f"{p.path}: {c}" for p, c in zip(plans, per_source))
        raise ValueError(f"the sources store the gripper in different conventions ({listing}); declare the convention of "
                         "every source (gripper=[...] / --gripper pm1 unit ...) so they are mapped to the first one's "
                         "while converting.")
    else:
        convention = known[0] if known else None
    return {"convention": convention, "index": index, "per_source": per_source}
