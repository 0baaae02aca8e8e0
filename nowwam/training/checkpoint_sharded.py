"""Sharded checkpoints (FSDP2) through ``torch.distributed.checkpoint``: atomic, verified, pickle-restricted.

Layout of one checkpoint, a folder ``checkpoints/step_<N>.dcp/``:

* ``.metadata`` and ``__<rank>_0.distcp``: DCP's files (every rank writes its
  own shards of the weights, the optimiser state and the EMA);
* ``trainer.pt``: the rest of the trainer state (step, config, scheduler,
  sampler, RNG, normalisers...), plain tensors and containers, read with
  ``torch.load(weights_only=True)``;
* ``manifest.json``: size and CRC-32 of every other file, written last.

Atomic: everything is written into a hidden ``.step_<N>.dcp.<random>.tmp``
folder, which rank 0 renames to ``step_<N>.dcp`` only after every rank has
finished writing (a barrier) and the manifest is on disk. A crash before the
rename leaves only the hidden folder, which
:func:`~nowwam.training.checkpoint.clean_stale_temp_files` removes at the next
start; a crash after it leaves a complete checkpoint.

Verified: :func:`check_sharded_checkpoint` re-reads every file against the
manifest (missing, truncated or altered files are named) and reads the
metadata, so a broken newest checkpoint is skipped and quarantined like a
broken ``.pt`` file, *before* the collective load starts.

Pickle: DCP stores its ``.metadata`` with :mod:`pickle` and loads it with
``pickle.load``, and stores non-tensor leaves (the optimiser's
``param_groups``) as ``torch.save`` bytes that its default planner loads
with ``weights_only=False``. Here the metadata is read by
:class:`SafeFileSystemReader` with an unpickler that only resolves DCP's own
metadata classes, ``torch.Size``, dtypes and ``pathlib`` paths (anything else
raises :class:`~nowwam.training.checkpoint_io.CheckpointError`), and the bytes
leaves by :class:`SafeLoadPlanner` with ``weights_only=True``.
"""
from __future__ import annotations

import io
import json
import os
import pickle
import shutil
import zlib
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint import FileSystemReader, FileSystemWriter
from torch.distributed.checkpoint.default_planner import DefaultLoadPlanner, _EmptyStateDictLoadPlanner
from torch.distributed.checkpoint._traverse import set_element  # what DefaultLoadPlanner.load_bytes uses
from torch.distributed.checkpoint.metadata import StorageMeta

from nowwam.safe_write import UnsafePathError, make_temp_dir_beside, resolve_inside
from nowwam.training.checkpoint_io import CheckpointError, atomic_save, read_checkpoint_file

__all__ = [
    "SHARDED_SUFFIX",
    "SafeFileSystemReader",
    "SafeLoadPlanner",
    "save_sharded",
    "load_sharded",
    "check_sharded_checkpoint",
    "read_dcp_metadata",
    "read_trainer_state",
    "load_sharded_as_full",
]

SHARDED_SUFFIX = ".dcp"
_TRAINER_FILE = "trainer.pt"
_MANIFEST = "manifest.json"

# what DCP's metadata pickle may name (module, attribute); dtypes are allowed separately
_METADATA_GLOBALS = {
    ("torch.distributed.checkpoint.metadata", n)
    for n in ("Metadata", "MetadataIndex", "StorageMeta", "TensorProperties", "TensorStorageMetadata",
              "BytesStorageMetadata", "ChunkStorageMetadata", "_MEM_FORMAT_ENCODING")
} | {
    ("torch.distributed.checkpoint.filesystem", "_StorageInfo"),
    ("torch", "Size"),
    ("torch.serialization", "_get_layout"),
    ("pathlib", "PosixPath"),
    ("pathlib", "WindowsPath"),
    ("pathlib", "PurePosixPath"),
}


class _MetadataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _METADATA_GLOBALS:
            return super().find_class(module, name)
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        raise CheckpointError(f"DCP metadata names {module}.{name}, which is not a DCP metadata class; refusing "
                              "to unpickle it")


def read_dcp_metadata(path: str | os.PathLike):
    """DCP's ``.metadata`` of the checkpoint folder ``path``, unpickled with the allow-list above.

    The result must be a DCP ``Metadata`` whose storage entries all name
    files inside ``path`` (a forged ``relative_path`` such as
    ``../../x.distcp`` would make the load read any file you can read).

    Raises:
        CheckpointError: missing, corrupt, not DCP metadata, naming any other
            Python object, or pointing outside the folder.
    """
    from torch.distributed.checkpoint.metadata import Metadata  # noqa: PLC0415

    file = Path(path) / ".metadata"
    try:
        with open(file, "rb") as f:
            metadata = _MetadataUnpickler(f).load()
    except CheckpointError:
        raise
    except Exception as err:  # noqa: BLE001 - re-raised with the path
        raise CheckpointError(f"could not read DCP metadata {str(file)!r}: {err}") from err
    if not isinstance(metadata, Metadata) or not isinstance(metadata.storage_data or {}, dict):
        raise CheckpointError(f"{str(file)!r} is not DCP metadata: it holds a {type(metadata).__name__}")
    for info in (metadata.storage_data or {}).values():
        relative = getattr(info, "relative_path", None)
        if not isinstance(relative, str):
            raise CheckpointError(f"{str(file)!r} is not DCP metadata: a storage entry has no relative_path")
        try:
            resolve_inside(Path(path) / relative, path, "DCP shard file")
        except UnsafePathError as err:
            raise CheckpointError(f"{str(file)!r} names the shard file {relative!r}, outside the checkpoint "
                                  f"folder: {err}") from err
    return metadata


class SafeFileSystemReader(FileSystemReader):
    """:class:`~torch.distributed.checkpoint.FileSystemReader` whose metadata is read without arbitrary unpickling."""

    def read_metadata(self, *args: Any, **kwargs: Any):
        if kwargs.get("rank") is not None:
            raise CheckpointError("per-rank DCP metadata files are not used by nowwam checkpoints")
        metadata = read_dcp_metadata(self.path)
        if getattr(metadata, "storage_meta", None) is None:
            metadata.storage_meta = StorageMeta()
        metadata.storage_meta.load_id = self.load_id
        return metadata


class SafeLoadPlanner(DefaultLoadPlanner):
    """DCP's default load planner, but non-tensor leaves are read with ``torch.load(weights_only=True)``."""

    def load_bytes(self, read_item, value: io.BytesIO) -> None:
        try:
            obj = torch.load(value, weights_only=True)
        except Exception as err:  # noqa: BLE001
            raise CheckpointError(f"refusing the checkpoint entry {read_item.dest_index.fqn!r}: {err}") from err
        if self.flatten_state_dict:
            set_element(self.original_state_dict, self.mappings[read_item.dest_index.fqn], obj)
        else:
            self.state_dict[read_item.dest_index.fqn] = obj


def _crc32(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            crc = zlib.crc32(block, crc)
    return crc


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _broadcast(value: Any) -> Any:
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)  # between this run's own processes
    return box[0]


def _barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def save_sharded(tensors: dict[str, Any], trainer_state: dict[str, Any], directory: str | os.PathLike,
                 step: int) -> Path:
    """Write ``directory/step_<step>.dcp`` atomically; a collective (every rank calls it).

    Args:
        tensors: the DCP state (``{"model": ..., "optim": ..., "ema": ...}``
            from ``get_model_state_dict`` / ``get_optimizer_state_dict``).
        trainer_state: the rest, written by rank 0 as ``trainer.pt``.

    Returns:
        the checkpoint folder.

    Examples:
        One process (no process group), read back whole:

        >>> import tempfile, warnings
        >>> warnings.simplefilter("ignore")  # DCP notes that it saves in a single process
        >>> lin = torch.nn.Linear(2, 1)
        >>> folder = save_sharded({"model": lin.state_dict()}, {"step": 3, "config": {}}, tempfile.mkdtemp(), 3)
        >>> folder.name, check_sharded_checkpoint(folder)["step"]
        ('step_00000003.dcp', 3)
        >>> torch.equal(load_sharded_as_full(folder)["loss"]["model.weight"], lin.weight.detach())
        True
    """
    directory = Path(directory)
    final = directory / f"step_{step:08d}{SHARDED_SUFFIX}"
    tmp = None
    if _rank() == 0:
        directory.mkdir(parents=True, exist_ok=True)
        tmp = make_temp_dir_beside(final)  # mkdir's mode less the umask: mkdtemp's 0700 would survive the rename
    tmp = Path(_broadcast(tmp))
    try:
        dcp.save(tensors, storage_writer=FileSystemWriter(tmp, sync_files=True))
        _barrier()  # every rank's shards are on disk
        if _rank() == 0:
            atomic_save(trainer_state, tmp / _TRAINER_FILE)
            files = sorted(p for p in tmp.iterdir() if p.is_file() and p.name != _MANIFEST)
            manifest = {p.name: {"size": p.stat().st_size, "crc32": _crc32(p)} for p in files}
            with open(tmp / _MANIFEST, "w") as f:
                json.dump({"format": "nowwam-dcp-1", "step": step, "files": manifest}, f, indent=1)
                f.flush()
                os.fsync(f.fileno())
            _fsync_dir(tmp)
            if final.exists():  # an older save of the same step (e.g. the final save after a periodic one)
                shutil.rmtree(final)
            os.replace(tmp, final)
            _fsync_dir(directory)
    except BaseException:
        if _rank() == 0 and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    _barrier()  # nobody moves on before the rename
    return final


def _read_manifest(path: Path) -> dict[str, dict[str, int]]:
    """``manifest.json``'s ``files``: plain names of this folder -> ``{"size": int, "crc32": int}``."""
    try:
        manifest = json.loads((path / _MANIFEST).read_text())
        files = manifest["files"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"sharded checkpoint {str(path)!r} has no readable {_MANIFEST} ({err}); it was not "
                              "completely written") from err
    if not isinstance(files, dict):
        raise CheckpointError(f"sharded checkpoint {str(path)!r}: {_MANIFEST} 'files' is a {type(files).__name__}, "
                              "not a mapping")
    for name, want in files.items():
        if not isinstance(name, str) or name in ("", ".", "..") or "/" in name or "\\" in name:
            raise CheckpointError(f"sharded checkpoint {str(path)!r}: {_MANIFEST} names {name!r}, not a file of "
                                  "the folder")
        if not (isinstance(want, dict) and all(type(want.get(k)) is int for k in ("size", "crc32"))):
            raise CheckpointError(f"sharded checkpoint {str(path)!r}: {_MANIFEST} entry {name!r} is {want!r}, "
                                  "not {'size': int, 'crc32': int}")
    return files


def check_sharded_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Verify a ``step_<N>.dcp`` folder against its manifest and return its ``trainer.pt`` state.

    Raises:
        CheckpointError: no manifest, a file missing, truncated or altered
            (CRC-32), unreadable metadata, or a trainer state holding code.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{str(path)!r} is not a sharded checkpoint folder")
    files = _read_manifest(path)
    for name, want in files.items():
        file = path / name
        if not file.is_file():
            raise CheckpointError(f"sharded checkpoint {str(path)!r} lacks {name}")
        size = file.stat().st_size
        if size != want["size"]:
            raise CheckpointError(f"sharded checkpoint {str(path)!r}: {name} has {size} bytes, expected {want['size']}")
        if _crc32(file) != want["crc32"]:
            raise CheckpointError(f"sharded checkpoint {str(path)!r}: {name} is altered (CRC-32 mismatch)")
    if ".metadata" not in files or _TRAINER_FILE not in files:
        raise CheckpointError(f"sharded checkpoint {str(path)!r}: the manifest lists no .metadata or {_TRAINER_FILE}")
    read_dcp_metadata(path)
    return read_trainer_state(path)


def read_trainer_state(path: str | os.PathLike) -> dict[str, Any]:
    """The ``trainer.pt`` part of a ``step_<N>.dcp`` folder, unverified, with ``"sharded_checkpoint"`` naming it."""
    state = read_checkpoint_file(Path(path) / _TRAINER_FILE)
    state["sharded_checkpoint"] = str(path)
    return state


def load_sharded(tensors: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """Load DCP tensors in place into ``tensors`` (same structure as saved); a collective."""
    dcp.load(tensors, storage_reader=SafeFileSystemReader(path), planner=SafeLoadPlanner())
    return tensors


class _SafeFullPlanner(_EmptyStateDictLoadPlanner):
    """DCP's rebuild-from-metadata planner (one process, full tensors) with the safe bytes loading."""

    load_bytes = SafeLoadPlanner.load_bytes


def load_sharded_as_full(path: str | os.PathLike) -> dict[str, Any]:
    """One process, no process group: a sharded checkpoint as the single-file layout (for bundles, export, reports).

    Verifies the folder (:func:`check_sharded_checkpoint`), then reads the
    full weights and EMA (not the optimiser state) and returns the trainer
    state with ``"loss"`` (``model.<name>`` keys) and ``"ema"``
    (``module.<name>`` keys, as :class:`~torch.optim.swa_utils.AveragedModel`
    writes them) filled in, so that code reading ``step_<N>.pt`` files reads
    it unchanged. Uses DCP's private ``_load_state_dict`` (torch 2.13).
    """
    from torch.distributed.checkpoint.state_dict_loader import _load_state_dict  # noqa: PLC0415 - private API

    state = check_sharded_checkpoint(path)
    full: dict[str, Any] = {}
    _load_state_dict(state_dict=full, storage_reader=SafeFileSystemReader(path), process_group=None, no_dist=True,
                     planner=_SafeFullPlanner(keys={"model", "ema"}))
    state["loss"] = {**{f"model.{k}": v for k, v in full.get("model", {}).items()}, **state.get("loss_rest", {})}
    ema = full.get("ema")
    state["ema"] = None if ema is None else {
        **{f"module.{k}": v for k, v in ema.items() if k != "n_averaged"},
        "n_averaged": ema.get("n_averaged", torch.tensor(0)),
    }
    return state
