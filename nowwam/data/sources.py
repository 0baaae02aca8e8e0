"""Several datasets in one run: resolve paths to sources and convert them together.

The authors train one model on the four LIBERO suites at once.
:func:`load_datasets` takes a list of sources, each a LeRobot folder (v2.x or
v3.0), an ``.hdf5`` demo file or a folder of them, and converts them into one
:class:`~nowwam.data.FrameDataset` (see :mod:`nowwam.data.convert` for how
tasks, statistics, the per-frame source and the gripper convention are
merged). The feature names of each source come from, in this order, the
source's own :class:`DatasetSpec`, the ``key_map`` / ``layout`` argument, or
the named layout whose features the dataset has (:mod:`nowwam.data.layouts`).
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from tensordict.utils import NestedKey

from nowwam.data.convert import GRIPPER_AUTO, SourcePlan, convert_sources
from nowwam.data.dataset import FrameDataset
from nowwam.data.layouts import LIBERO_HDF5_LAYOUT, guess_layout, parse_key_map
from nowwam.data.lerobot import lerobot_plan
from nowwam.data.libero_hdf5 import libero_hdf5_plan

__all__ = ["DatasetSpec", "conversion_name", "source_kind", "guess_layout", "resolve_sources", "load_datasets"]


@dataclass
class DatasetSpec:
    """One source of a multi-source run.

    Attributes:
        path: a LeRobot dataset folder, an ``.hdf5`` file, or a folder of ``.hdf5`` files.
        key_map: feature map, a layout name, or ``None`` (the run's, or guessed).
        gripper: ``"pm1"``, ``"unit"``, ``"auto"`` (infer), ``"none"``, or
            ``None`` (the run's).
        episodes: LeRobot ``episode_index`` subset (LeRobot only).
    """

    path: str | os.PathLike
    key_map: Mapping[str, NestedKey] | str | None = None
    gripper: str | None = None
    episodes: Sequence[int] | None = None


def conversion_name(sources: Sequence[str | os.PathLike | DatasetSpec]) -> str:
    """A folder name for the conversion of ``sources``: the source's name, or a hash of the list.

    Examples:
        >>> conversion_name(["/data/libero_goal"])
        'libero_goal'
        >>> conversion_name(["/data/a", "/data/b"]).startswith("2sources-")
        True
    """
    paths = [str(Path(s.path if isinstance(s, DatasetSpec) else s).resolve()) for s in sources]
    if len(paths) == 1:
        return Path(paths[0]).name
    return f"{len(paths)}sources-{hashlib.sha256(chr(0).join(paths).encode()).hexdigest()[:10]}"


def source_kind(path: str | os.PathLike) -> str:
    """``"lerobot"`` for a folder with ``meta/info.json``, ``"libero_hdf5"`` for HDF5 files.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp()); (d / "meta").mkdir(); _ = (d / "meta" / "info.json").write_text("{}")
        >>> source_kind(d)
        'lerobot'
    """
    p = Path(path)
    if p.is_dir():
        if (p / "meta" / "info.json").is_file():
            return "lerobot"
        if any(p.glob("*.hdf5")):
            return "libero_hdf5"
        raise FileNotFoundError(f"dataset {p}: neither a LeRobot dataset (no meta/info.json) nor a folder of .hdf5 files.")
    if p.is_file():
        if p.suffix in (".hdf5", ".h5"):
            return "libero_hdf5"
        raise ValueError(f"dataset {p}: a file that is not .hdf5; pass a LeRobot dataset folder or HDF5 demo files.")
    raise FileNotFoundError(f"dataset {p} not found.")


def resolve_sources(
    sources: Sequence[str | os.PathLike | DatasetSpec],
    *,
    key_map: Mapping[str, NestedKey] | str | Sequence[Mapping[str, NestedKey] | str | None] | None = None,
    gripper: str | Sequence[str | None] | None = GRIPPER_AUTO,
    rotate_180: bool = True,
) -> list[SourcePlan]:
    """Turn paths / specs into reader plans (reads only metadata).

    Args:
        sources: LeRobot folders, ``.hdf5`` files, folders of ``.hdf5`` files
            (each folder or file is one source), or :class:`DatasetSpec`.
        key_map: feature map or layout name for every source that does not
            name its own, or a list of them, one per source (``None`` entries:
            the default), the default being the guessed layout for LeRobot and
            the LIBERO layout for HDF5. A map whose names hold no ``/`` (LeRobot feature names)
            applies to the LeRobot sources only; HDF5 sources then keep the
            LIBERO HDF5 layout (``obs/agentview_rgb``, ...).
        gripper: one convention for all sources or one per source.
        rotate_180: HDF5 camera rotation (see :mod:`nowwam.data.libero_hdf5`).
    """
    specs = [s if isinstance(s, DatasetSpec) else DatasetSpec(s) for s in sources]
    if not specs:
        raise ValueError("load_datasets: no datasets given.")
    seen = [str(Path(s.path).resolve()) for s in specs]
    dup = sorted({p for p in seen if seen.count(p) > 1})
    if dup:
        raise ValueError(f"load_datasets: datasets given twice: {dup}.")
    grippers = _per_source(gripper, len(specs), "gripper conventions", single=(str,))
    key_maps = _per_source(key_map, len(specs), "feature maps", single=(str, Mapping))
    plans = []
    for spec, g, km_default in zip(specs, grippers, key_maps):
        kind = source_kind(spec.path)
        conv = spec.gripper if spec.gripper is not None else g
        chosen = spec.key_map if spec.key_map is not None else km_default
        if kind == "lerobot":
            km = parse_key_map(chosen) if chosen is not None else guess_layout(spec.path)
            plans.append(lerobot_plan(spec.path, key_map=km, episodes=spec.episodes, gripper=conv))
        else:
            if spec.episodes is not None:
                raise ValueError(f"load_datasets: episodes= is for LeRobot datasets; {spec.path} is HDF5.")
            km = parse_key_map(chosen) if chosen is not None else dict(LIBERO_HDF5_LAYOUT)
            if chosen is not None and not any("/" in k for k in km):
                km = dict(LIBERO_HDF5_LAYOUT)  # a LeRobot layout given for every source: HDF5 keeps its own names
            plans.append(libero_hdf5_plan(spec.path, key_map=km, rotate_180=rotate_180, gripper=conv, name=str(spec.path)))
    return plans


def _per_source(value, n: int, what: str, single: tuple[type, ...]) -> list:
    """One value for every source, or a list of one per source."""
    if value is None or isinstance(value, single):
        return [value] * n
    values = list(value)
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise ValueError(f"load_datasets: {len(values)} {what} for {n} datasets; give one for all or one per dataset.")
    return values


def load_datasets(
    sources: Sequence[str | os.PathLike | DatasetSpec],
    out_dir: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] | str | Sequence[Mapping[str, NestedKey] | str | None] | None = None,
    gripper: str | Sequence[str | None] | None = GRIPPER_AUTO,
    gripper_index: int = -1,
    rotate_180: bool = True,
    chunk_size: int | None = 16,
    pad: str = "repeat",
    pad_action_dim: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    image_size: int | Sequence[int] | None = None,
    pad_state_dim: int | None = None,
) -> FrameDataset:
    """Convert several LeRobot / HDF5 sources into one memory-mapped :class:`~nowwam.data.FrameDataset`.

    Args:
        sources: see :func:`resolve_sources`.
        out_dir: where the converted frames go (reused while the sources and
            options are unchanged).
        key_map / gripper / rotate_180: see :func:`resolve_sources`.
        gripper_index: the gripper's position in the action (before padding).
        chunk_size / pad / pad_action_dim: see
            :func:`~nowwam.data.frame_writer.build_frame_dataset`.
        overwrite: replace a conversion of other sources / options.
        progress: tqdm bar.
        image_size: store the camera frames at this side or ``(H, W)``,
            resized as evaluation resizes (see
            :mod:`nowwam.data.frame_size`); ``None``: the source's size.
        pad_state_dim: zero-pad the state to this many dims, marking the
            padding in ``"state_dim_is_valid"`` (mixed embodiments).

    Returns:
        the dataset: frames of all sources (``"source"`` says which),
        statistics over the union, the merged task table, and
        ``info["gripper"]`` (convention + index) for the policy bundle.

    Examples:
        >>> import tempfile, torch, os
        >>> from nowwam.data import LeRobotWriter
        >>> roots = [tempfile.mkdtemp(), tempfile.mkdtemp()]
        >>> for i, root in enumerate(roots):
        ...     with LeRobotWriter(root, fps=10, camera_features=[]) as w:
        ...         gripper = torch.tensor([[-1.0], [1.0]]) if i == 0 else torch.tensor([[1.0], [0.0]])
        ...         _ = w.add_episode({"state": torch.zeros(2, 8), "actions": torch.cat([torch.zeros(2, 6), gripper], -1)},
        ...                           task=f"task {i}")
        >>> ds = load_datasets(roots, tempfile.mkdtemp(), key_map="state=observation.state,actions=action",
        ...                    gripper=["pm1", "unit"], progress=False)   # the second is mapped to the first's
        >>> ds.tasks, ds.data["source"].tolist(), ds.info["gripper"]["convention"]
        (['task 0', 'task 1'], [0, 0, 1, 1], 'pm1')
        >>> ds.data["action"][:, -1].tolist()
        [-1.0, 1.0, -1.0, 1.0]
    """
    plans = resolve_sources(sources, key_map=key_map, gripper=gripper, rotate_180=rotate_180)
    return convert_sources(plans, out_dir, chunk_size=chunk_size, pad=pad, pad_action_dim=pad_action_dim,
                           gripper_index=gripper_index, overwrite=overwrite, progress=progress, image_size=image_size,
                           pad_state_dim=pad_state_dim)
