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

The instruction comes from ``problem_info``; a file without one gets it from
its name as LIBERO does (``KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` ->
``"turn on the stove"``, see :func:`instruction_from_filename`).

Cameras are the mapped datasets whose name holds ``rgb`` or ``image``; they
must be ``uint8 [N, H, W, 3]`` (integer images within 0..255 are cast
exactly; float images are refused rather than silently stored unrotated).

Images: MuJoCo renders upside down and the raw demos keep that; the LeRobot
LIBERO sets and the evaluation loop rotate frames by 180 degrees, so
``rotate_180=True`` (default) does the same, giving frames that match.
"""
from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict.utils import NestedKey

from nowwam.data.convert import SourcePlan, convert_sources
from nowwam.data.dataset import FrameDataset, key_to_str
from nowwam.data.layouts import LIBERO_HDF5_LAYOUT
from nowwam.keys import ACTION_KEY

__all__ = [
    "LIBERO_HDF5_KEY_MAP",
    "instruction_from_filename",
    "libero_hdf5_plan",
    "load_libero_hdf5",
    "read_libero_instruction",
    "resolve_hdf5_files",
]

#: Raw LIBERO HDF5 path (relative to ``data/demo_i``) -> nowwam key.
LIBERO_HDF5_KEY_MAP: dict[str, NestedKey] = dict(LIBERO_HDF5_LAYOUT)

#: A mapped dataset whose last path component contains one of these is a camera.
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


def resolve_hdf5_files(files: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """Expand files and folders (their ``*.hdf5`` files, sorted) into a list of files.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "b_demo.hdf5").write_bytes(b""); _ = (d / "a_demo.hdf5").write_bytes(b"")
        >>> [p.name for p in resolve_hdf5_files([d])]
        ['a_demo.hdf5', 'b_demo.hdf5']
    """
    items = [files] if isinstance(files, (str, os.PathLike)) else list(files)
    if not items:
        raise ValueError("LIBERO HDF5: no files given.")
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("*.hdf5"))
            if not found:
                raise FileNotFoundError(f"LIBERO HDF5: no .hdf5 files in folder {p}.")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"LIBERO HDF5: {p} is neither a file nor a folder.")
    dup = sorted({str(p) for p in out if out.count(p) > 1})
    if dup:
        raise ValueError(f"LIBERO HDF5: files given twice: {dup[:5]}.")
    return out


def instruction_from_filename(path: str | os.PathLike) -> str:
    """The instruction LIBERO derives from a demo file name.

    The ``_demo`` suffix goes, an upper-case scene prefix (``KITCHEN_SCENE3_``,
    ``LIVING_ROOM_SCENE10_``) goes, and underscores become spaces.

    Examples:
        >>> instruction_from_filename("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5")
        'turn on the stove'
        >>> instruction_from_filename("pick_up_the_black_bowl_demo.hdf5")
        'pick up the black bowl'
    """
    stem = Path(path).name
    stem = re.sub(r"\.hdf5$", "", stem)
    stem = re.sub(r"_demo$", "", stem)
    stem = re.sub(r"^[A-Z0-9_]*SCENE\d+_", "", stem)
    return " ".join(stem.split("_")).strip()


def read_libero_instruction(f, path: Path) -> str:
    """The instruction of an open LIBERO demo file.

    From ``data.attrs["problem_info"]["language_instruction"]``; when the file
    has no ``problem_info`` (or it names no instruction), from the file name
    (:func:`instruction_from_filename`).
    """
    if "data" not in f:
        raise KeyError(f"LIBERO HDF5: {path} has no 'data' group; top-level keys: {list(f.keys())}.")
    raw = f["data"].attrs.get("problem_info")
    text = None
    if raw is not None:
        if isinstance(raw, bytes):
            raw = raw.decode()
        try:
            info = json.loads(raw)
        except (TypeError, json.JSONDecodeError) as err:
            raise ValueError(f"LIBERO HDF5: problem_info in {path} is not valid JSON: {err}.") from err
        text = info.get("language_instruction") if isinstance(info, dict) else None
    if not isinstance(text, str) or not text.strip():
        text = instruction_from_filename(path)
        if not text:
            raise KeyError(f"LIBERO HDF5: {path} has no problem_info language_instruction and its file name gives none.")
    return " ".join(text.split())


def _demo_names(f, path: Path) -> list[str]:
    names = [n for n in f["data"].keys() if re.fullmatch(r"demo_\d+", n)]
    if not names:
        raise KeyError(f"LIBERO HDF5: {path} has no demo_<i> groups under 'data'.")
    return sorted(names, key=lambda n: int(n.split("_")[1]))


def _is_camera(src: str) -> bool:
    leaf = src.rsplit("/", 1)[-1].lower()
    return any(h in leaf for h in _IMAGE_HINT)


def _camera(arr: np.ndarray, rotate_180: bool, where: str) -> np.ndarray:
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"LIBERO HDF5: camera {where} has shape {arr.shape}; expected [N, H, W, 3].")
    if arr.dtype != np.uint8:
        if arr.dtype.kind not in "iu":
            raise ValueError(f"LIBERO HDF5: camera {where} is {arr.dtype}; images must be uint8 (0..255). "
                             "Convert it (e.g. (x * 255).round().astype(np.uint8)) or map it to a non-camera key name.")
        if arr.size and (arr.min() < 0 or arr.max() > 255):
            raise ValueError(f"LIBERO HDF5: camera {where} is {arr.dtype} with values {arr.min()}..{arr.max()}, outside 0..255.")
        arr = arr.astype(np.uint8)
    if rotate_180:
        arr = arr[:, ::-1, ::-1]
    return arr.transpose(0, 3, 1, 2)


def _read_demo(group, key_map: Mapping[str, NestedKey], rotate_180: bool, where: str) -> dict[NestedKey, torch.Tensor]:
    parts: dict[NestedKey, list[np.ndarray]] = {}
    for src, key in key_map.items():
        if src not in group:
            raise KeyError(f"LIBERO HDF5: {where} has no dataset {src!r}; available under obs: {sorted(group['obs'].keys()) if 'obs' in group else []}.")
        try:
            arr = np.asarray(group[src][()])
        except OSError as err:
            raise ValueError(f"LIBERO HDF5: cannot read {where}/{src} (corrupted): {err}") from err
        if _is_camera(src) or (arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3):
            arr = _camera(arr, rotate_180, f"{where}/{src}")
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


def libero_hdf5_plan(
    files: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    key_map: Mapping[str, NestedKey] = LIBERO_HDF5_KEY_MAP,
    rotate_180: bool = True,
    max_demos_per_file: int | None = None,
    gripper: str | None = None,
    name: str | None = None,
) -> SourcePlan:
    """Describe LIBERO HDF5 files for :func:`~nowwam.data.convert.convert_sources` (reads metadata only)."""
    paths = resolve_hdf5_files(files)
    if ACTION_KEY not in key_map.values():
        raise ValueError(f"load_libero_hdf5: the key map must send a dataset to {ACTION_KEY!r}; got {dict(key_map)}.")
    # scan: instructions, demo names and lengths (cheap: metadata only)
    plan: list[tuple[Path, str, int]] = []
    tasks: list[str] = []
    task_of: dict[Path, int] = {}
    for path in paths:
        with _open(path) as f:
            text = read_libero_instruction(f, path)
            if text not in tasks:
                tasks.append(text)
            task_of[path] = tasks.index(text)
            for demo in _demo_names(f, path)[:max_demos_per_file]:
                if "actions" not in f["data"][demo]:
                    raise KeyError(f"LIBERO HDF5: {path}:data/{demo} has no 'actions'.")
                plan.append((path, demo, int(f["data"][demo]["actions"].shape[0])))
    common = Path(os.path.commonpath([str(p.resolve().parent) for p in paths]))
    key_map_str = {k: key_to_str(v) for k, v in key_map.items()}

    def _read(skip: int = 0):
        todo = plan[skip:]
        for path in paths:
            if not any(p == path for p, _, _ in todo):
                continue
            with _open(path) as f:
                for p, demo, _ in todo:
                    if p == path:
                        yield _read_demo(f["data"][demo], key_map, rotate_180, f"{path}:data/{demo}"), task_of[path]

    if name is None:
        name = str(files) if isinstance(files, (str, os.PathLike)) else (str(paths[0]) if len(paths) == 1 else f"{len(paths)} HDF5 files in {common}")
    return SourcePlan(
        kind="libero_hdf5", path=name, root=common, files=[p.resolve() for p in paths],
        options={"reader": "libero_hdf5", "key_map": key_map_str, "rotate_180": rotate_180, "max_demos_per_file": max_demos_per_file},
        tasks=tasks,
        episodes=[(f"{p}:data/{demo}", int(demo.split("_")[1]), n) for p, demo, n in plan],
        read=_read,
        info={"source_files": [str(p) for p in paths], "demos": [f"{p.name}:{d}" for p, d, _ in plan], "key_map": key_map_str},
        gripper=gripper,
    )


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
    gripper: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    image_size: int | Sequence[int] | None = None,
    pad_state_dim: int | None = None,
) -> FrameDataset:
    """Convert raw LIBERO HDF5 demo files into a memory-mapped :class:`FrameDataset`.

    Args:
        files: an ``.hdf5`` file, a folder of them, or a list of files and/or folders.
        out_dir: where the converted frames go.
        key_map: demo-relative dataset path -> nowwam key (see module docs).
        rotate_180: rotate camera frames by 180 degrees (see module docs).
        max_demos_per_file: keep only the first demos of each file.
        chunk_size / pad / pad_action_dim: see
            :func:`~nowwam.data.frame_writer.build_frame_dataset`.
        gripper: the gripper convention (``"pm1"``, ``"unit"``, ``"auto"``,
            see :mod:`nowwam.data.gripper`); ``None`` records none.
        overwrite: replace a conversion of another source / other options
            (only the conversion in ``out_dir`` is deleted).
        progress: show a tqdm bar.
        image_size: store the camera frames at this side or ``(H, W)``,
            resized as evaluation resizes (see
            :mod:`nowwam.data.frame_size`); ``None``: the source's size.
        pad_state_dim: zero-pad the state to this many dims, marking the
            padding in ``"state_dim_is_valid"`` (mixed embodiments).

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
    plan = libero_hdf5_plan(files, key_map=key_map, rotate_180=rotate_180, max_demos_per_file=max_demos_per_file, gripper=gripper)
    return convert_sources([plan], out_dir, chunk_size=chunk_size, pad=pad, pad_action_dim=pad_action_dim,
                           overwrite=overwrite, progress=progress, image_size=image_size,
                           pad_state_dim=pad_state_dim)
