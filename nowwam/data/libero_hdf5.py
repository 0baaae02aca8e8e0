"""Read raw LIBERO HDF5 demonstrations into a memory-mapped :class:`FrameDataset`.

One file per task (``<task>_demo.hdf5``)::

    data/                     attrs: problem_info (JSON, "language_instruction"), bddl_file_name, env_args
    data/demo_<i>/actions     float [N, 7]
    data/demo_<i>/obs/{agentview_rgb, eye_in_hand_rgb}   uint8 [N, H, W, 3]
    data/demo_<i>/obs/{ee_pos, ee_ori, ee_states, gripper_states, joint_states}
    data/demo_<i>/{states, robot_states, rewards, dones}

The key map sends dataset paths (relative to a demo group) to nowwam keys.
Several paths mapped to the *same* key are concatenated along the last dim in
key-map order: the default builds the 8-dim state from ``ee_pos`` (3),
``ee_ori`` (3) and ``gripper_states`` (2) *as stored* (no orientation
conversion is done here; map other paths to change the state).

Images: MuJoCo renders upside down and the raw demos keep that; the LeRobot
LIBERO sets and the evaluation loop rotate frames by 180 degrees, so
``rotate_180=True`` (default) does the same, giving frames that match.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict.utils import NestedKey

from nowwam.data.dataset import FrameDataset, build_frame_dataset, files_fingerprint, key_to_str
from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY

__all__ = ["LIBERO_HDF5_KEY_MAP", "load_libero_hdf5", "read_libero_instruction"]

#: Raw LIBERO HDF5 path (relative to ``data/demo_i``) -> nowwam key.
LIBERO_HDF5_KEY_MAP: dict[str, NestedKey] = {
    "obs/agentview_rgb": IMAGE_KEY,
    "obs/eye_in_hand_rgb": WRIST_IMAGE_KEY,
    "obs/ee_pos": STATE_KEY,
    "obs/ee_ori": STATE_KEY,
    "obs/gripper_states": STATE_KEY,
    "actions": ACTION_KEY,
}

_IMAGE_HINT = ("rgb", "image")


def _h5py():
    try:
        import h5py
    except ImportError as err:  # pragma: no cover
        raise ImportError("nowwam.data.libero_hdf5 needs h5py: `pip install h5py`.") from err
    return h5py


def _open(path: Path):
    h5py = _h5py()
    if not path.is_file():
        raise FileNotFoundError(f"LIBERO HDF5: file {path} not found.")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"LIBERO HDF5: cannot open {path} (corrupted or not HDF5): {err}") from err


def read_libero_instruction(f, path: Path) -> str:
    """The ``language_instruction`` from ``data.attrs["problem_info"]`` of an open file."""
    if "data" not in f:
        raise KeyError(f"LIBERO HDF5: {path} has no 'data' group; top-level keys: {list(f.keys())}.")
    raw = f["data"].attrs.get("problem_info")
    if raw is None:
        raise KeyError(f"LIBERO HDF5: {path} data.attrs has no 'problem_info'; attrs: {list(f['data'].attrs.keys())}.")
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        info = json.loads(raw)
    except (TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"LIBERO HDF5: problem_info in {path} is not valid JSON: {err}.") from err
    text = info.get("language_instruction")
    if not isinstance(text, str) or not text.strip():
        raise KeyError(f"LIBERO HDF5: problem_info in {path} has no 'language_instruction'; keys: {sorted(info)}.")
    return " ".join(text.split())


def _demo_names(f, path: Path) -> list[str]:
    names = [n for n in f["data"].keys() if re.fullmatch(r"demo_\d+", n)]
    if not names:
        raise KeyError(f"LIBERO HDF5: {path} has no demo_<i> groups under 'data'.")
    return sorted(names, key=lambda n: int(n.split("_")[1]))


def _read_demo(group, key_map: Mapping[str, NestedKey], rotate_180: bool, where: str) -> dict[NestedKey, torch.Tensor]:
    parts: dict[NestedKey, list[np.ndarray]] = {}
    for src, key in key_map.items():
        if src not in group:
            raise KeyError(f"LIBERO HDF5: {where} has no dataset {src!r}; available under obs: {sorted(group['obs'].keys()) if 'obs' in group else []}.")
        try:
            arr = np.asarray(group[src][()])
        except OSError as err:
            raise ValueError(f"LIBERO HDF5: cannot read {where}/{src} (corrupted): {err}") from err
        if arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3:
            if rotate_180:
                arr = arr[:, ::-1, ::-1]
            arr = arr.transpose(0, 3, 1, 2)
        elif arr.dtype.kind == "f":
            arr = arr.astype(np.float32)
            if arr.ndim == 1:
                arr = arr[:, None]
        parts.setdefault(key, []).append(np.ascontiguousarray(arr))
    out = {}
    for key, arrs in parts.items():
        if len(arrs) == 1:
            out[key] = torch.from_numpy(arrs[0])
            continue
        if any(a.ndim != 2 for a in arrs):
            raise ValueError(f"LIBERO HDF5: {where}: only [N, D] entries can share key {key!r}; got shapes {[a.shape for a in arrs]}.")
        lengths = {a.shape[0] for a in arrs}
        if len(lengths) != 1:
            raise ValueError(f"LIBERO HDF5: {where}: entries for {key!r} have different lengths {sorted(lengths)}.")
        out[key] = torch.from_numpy(np.concatenate(arrs, -1))
    return out


def load_libero_hdf5(
    files: str | os.PathLike | Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] = LIBERO_HDF5_KEY_MAP,
    rotate_180: bool = True,
    max_demos_per_file: int | None = None,
    chunk_size: int | None = 16,
    pad: str = "repeat",
    pad_action_dim: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> FrameDataset:
    """Convert raw LIBERO HDF5 demo files into a memory-mapped :class:`FrameDataset`.

    Args:
        files: an ``.hdf5`` file, a folder of them, or a list of files.
        out_dir: where the converted frames go.
        key_map: demo-relative dataset path -> nowwam key (see module docs).
        rotate_180: rotate camera frames by 180 degrees (see module docs).
        max_demos_per_file: keep only the first demos of each file.
        chunk_size / pad / pad_action_dim: see
            :func:`~nowwam.data.dataset.build_frame_dataset`.
        overwrite: replace a conversion of another source / other options.
        progress: show a tqdm bar.

    Examples:
        >>> import h5py, json, tempfile, numpy as np, os
        >>> d = tempfile.mkdtemp(); path = os.path.join(d, "task_demo.hdf5")
        >>> with h5py.File(path, "w") as f:
        ...     g = f.create_group("data"); g.attrs["problem_info"] = json.dumps({"language_instruction": "pick it"})
        ...     _ = g.create_dataset("demo_0/actions", data=np.zeros((4, 7)))
        ...     _ = g.create_dataset("demo_0/obs/joint_states", data=np.zeros((4, 7)))
        >>> ds = load_libero_hdf5(path, os.path.join(d, "out"), progress=False,
        ...                       key_map={"actions": "action", "obs/joint_states": ("observation", "state")})
        >>> len(ds), ds.tasks
        (4, ['pick it'])
    """
    if isinstance(files, (str, os.PathLike)):
        p = Path(files)
        paths = sorted(p.glob("*.hdf5")) if p.is_dir() else [p]
        if p.is_dir() and not paths:
            raise FileNotFoundError(f"load_libero_hdf5: no .hdf5 files in {p}.")
    else:
        paths = [Path(x) for x in files]
    if not paths:
        raise ValueError("load_libero_hdf5: no files given.")
    if ACTION_KEY not in key_map.values():
        raise ValueError(f"load_libero_hdf5: the key map must send a dataset to {ACTION_KEY!r}; got {dict(key_map)}.")
    # scan: instructions, demo names and lengths (cheap: metadata only)
    plan: list[tuple[Path, str, int]] = []
    tasks: list[str] = []
    task_of: dict[Path, int] = {}
    total = 0
    for path in paths:
        with _open(path) as f:
            text = read_libero_instruction(f, path)
            if text not in tasks:
                tasks.append(text)
            task_of[path] = tasks.index(text)
            names = _demo_names(f, path)[:max_demos_per_file]
            for name in names:
                if "actions" not in f["data"][name]:
                    raise KeyError(f"LIBERO HDF5: {path}:data/{name} has no 'actions'.")
                n = int(f["data"][name]["actions"].shape[0])
                plan.append((path, name, n))
                total += n
    common = os.path.commonpath([str(p.resolve().parent) for p in paths])
    options = {
        "reader": "libero_hdf5", "key_map": {k: key_to_str(v) for k, v in key_map.items()}, "rotate_180": rotate_180,
        "max_demos_per_file": max_demos_per_file, "chunk_size": chunk_size, "pad": pad, "pad_action_dim": pad_action_dim,
    }
    fingerprint = files_fingerprint(common, [p.resolve() for p in paths], extra=options)
    if overwrite and (Path(out_dir) / "nowwam_dataset.json").exists():
        shutil.rmtree(out_dir)
    existing = FrameDataset.check_existing(out_dir, fingerprint)
    if existing is not None:
        return existing

    def _episodes():
        for path in paths:
            with _open(path) as f:
                for p, name, _ in plan:
                    if p != path:
                        continue
                    yield _read_demo(f["data"][name], key_map, rotate_180, f"{path}:data/{name}"), task_of[path]

    return build_frame_dataset(
        _episodes(),
        total_frames=total,
        out_dir=out_dir,
        tasks=tasks,
        fingerprint=fingerprint,
        info={"source_files": [str(p) for p in paths], "demos": [f"{p.name}:{n}" for p, n, _ in plan], "key_map": options["key_map"]},
        chunk_size=chunk_size,
        pad=pad,
        pad_action_dim=pad_action_dim,
        progress=progress,
        source=f"LIBERO HDF5 ({len(paths)} files)",
    )
