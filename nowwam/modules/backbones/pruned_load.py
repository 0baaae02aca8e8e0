"""Load only the kept blocks of a pretrained transformer, in the dtype asked for: no full fp32 copy first.

diffusers' ``from_pretrained`` (without ``accelerate``, which this library does
not depend on) builds the *whole* model in fp32 with random initialisation and
then copies every checkpoint tensor into it; NowWAM prunes afterwards. For
FLUX.2-klein-4B that is a 16 GB detour to keep 2.65 B parameters.
:func:`load_pruned_transformer` instead

1. reads the model's ``config.json`` and builds the *pruned* architecture on the
   ``meta`` device (no memory, no random init);
2. streams only the kept blocks' tensors out of the safetensors file(s) with
   ``safe_open`` (one tensor in memory at a time beyond the result), renames
   ``<group>.<old index>.`` to ``<group>.<new index>.``, casts each to the
   target dtype and assigns it into the model (``load_state_dict(assign=True)``).

The result holds exactly the tensors of ``from_pretrained`` + pruning (same
names, dtypes, values; ``tests/modules/backbones/test_pruned_load.py``), and
``benchmarks/load_memory.py`` measures the peak memory of both paths.
"""
from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

__all__ = ["HUB_KWARGS", "load_pruned_transformer", "resolve_model_folder", "weight_files"]

#: the ``from_pretrained`` keyword arguments the streaming path understands (passed to ``snapshot_download``)
HUB_KWARGS = frozenset({"revision", "cache_dir", "token", "local_files_only", "force_download"})

logger = logging.getLogger(__name__)

_SINGLE = "diffusion_pytorch_model.safetensors"
_INDEX = "diffusion_pytorch_model.safetensors.index.json"

# torch's CPU allocator aligns every storage to 64 bytes, and its GEMM kernels may round
# differently for an unaligned operand. safetensors >= 0.8 hands out tensors whose buffers are
# not aligned, so a parameter taken from it as is could give a forward that differs in the last
# bit from the same weights in torch-allocated tensors (measured: 1e-7 on the tiny FLUX.2).
_ALIGNMENT = 64


def _owned(t: torch.Tensor) -> torch.Tensor:
    """``t`` in a buffer of torch's own allocation (a copy only when ``t``'s is unaligned)."""
    return t.clone() if t.data_ptr() % _ALIGNMENT else t


def resolve_model_folder(path_or_id: str | os.PathLike, subfolder: str | None, *,
                         hub_kwargs: Mapping[str, Any] | None = None) -> Path:
    """The local folder holding ``config.json`` and the safetensors weights of a model.

    A local folder is taken as is (``subfolder`` inside it when it exists, the
    folder itself otherwise: a bare ``save_pretrained`` folder). A hub id is
    downloaded with ``snapshot_download``, restricted to ``subfolder``'s config
    and safetensors files (``hub_kwargs``: ``revision``, ``cache_dir``, ``token``...).
    """
    path = Path(path_or_id)
    if path.is_dir():
        return path / subfolder if subfolder is not None and (path / subfolder).is_dir() else path
    from huggingface_hub import snapshot_download

    prefix = f"{subfolder}/" if subfolder else ""
    root = snapshot_download(repo_id=str(path_or_id), allow_patterns=[f"{prefix}*.json", f"{prefix}*.safetensors"],
                             **dict(hub_kwargs or {}))
    return Path(root) / subfolder if subfolder else Path(root)


def weight_files(folder: Path) -> list[Path] | None:
    """The safetensors file(s) of a diffusers model folder (sharded or not); None without any."""
    if (folder / _INDEX).is_file():
        try:
            index = json.loads((folder / _INDEX).read_text(encoding="utf-8"))
            names = sorted(set(index["weight_map"].values()))
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{folder / _INDEX} is not a safetensors index (a 'weight_map'): {err}") from None
        # shard names are plain file names beside the index (a path in a downloaded index is not followed)
        bad = [n for n in names if not isinstance(n, str) or Path(n).name != n]
        if bad:
            raise ValueError(f"{folder / _INDEX} names shard(s) outside its folder: {bad}")
        files = [folder / n for n in names]
        missing = [n for n, f in zip(names, files) if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"{folder / _INDEX} names shard(s) that are not in the folder: {missing}")
        return files
    if (folder / _SINGLE).is_file():
        return [folder / _SINGLE]
    return None


def _renamer(keep: Mapping[str, Sequence[int]]):
    """``name -> new name`` (None: a dropped block) for ``{"transformer_blocks": [0, 3, ...], ...}``."""
    maps = {group: {old: new for new, old in enumerate(indices)} for group, indices in keep.items()}
    pattern = re.compile(r"^(" + "|".join(map(re.escape, keep)) + r")\.(\d+)\.(.*)$") if keep else None

    def rename(name: str) -> str | None:
        match = pattern.match(name) if pattern is not None else None
        if match is None:
            return name
        group, old, rest = match.group(1), int(match.group(2)), match.group(3)
        new = maps[group].get(old)
        return None if new is None else f"{group}.{new}.{rest}"

    return rename


def load_pruned_transformer(model_cls: type, folder: Path, *, config_overrides: Mapping[str, Any],
                            keep: Mapping[str, Sequence[int]], torch_dtype: torch.dtype | None = None,
                            name_or_path: str | os.PathLike | None = None):
    """``model_cls`` with only the ``keep`` blocks of the checkpoint in ``folder``, in ``torch_dtype``.

    Args:
        model_cls: a diffusers ``ModelMixin`` class (``Flux2Transformer2DModel``...).
        folder: a local model folder (:func:`resolve_model_folder`).
        config_overrides: the pruned sizes (``{"num_layers": 5, ...}``).
        keep: per block group (``ModuleList`` name), the kept indices of the
            checkpoint's blocks, in the order they are kept.
        torch_dtype: the parameters' dtype (None: float32, as ``from_pretrained``).
        name_or_path: recorded as the config's ``_name_or_path`` (as ``from_pretrained`` does).

    Raises:
        FileNotFoundError: no safetensors weights in ``folder``.
        ValueError: the checkpoint's tensors do not fill the pruned model
            exactly (missing, unexpected or misshapen names, listed).
    """
    from safetensors import safe_open

    files = weight_files(folder)
    if files is None:
        raise FileNotFoundError(f"{folder} holds no {_SINGLE} (or sharded {_INDEX}): cannot stream the kept blocks")
    config = dict(model_cls.load_config(str(folder)))
    config.update(config_overrides)
    dtype = torch.float32 if torch_dtype is None else torch_dtype
    with torch.device("meta"):  # the architecture only: no memory, no random initialisation
        model = model_cls.from_config(config)
    expected = model.state_dict()
    rename = _renamer(keep)
    state: dict[str, torch.Tensor] = {}
    unexpected, shapes = [], []
    for file in files:
        with safe_open(str(file), framework="pt") as f:
            for name in f.keys():
                target = rename(name)
                if target is None:
                    continue  # a pruned block: never read
                if target not in expected:
                    unexpected.append(name)
                    continue
                want = expected[target]
                shape = tuple(f.get_slice(name).get_shape())
                if shape != tuple(want.shape):
                    shapes.append(f"{name}: {shape} stored, {tuple(want.shape)} in the model")
                    continue
                keep_dtype = want.dtype if not want.is_floating_point() else dtype
                state[target] = _owned(f.get_tensor(name).to(keep_dtype))
    missing = [k for k in expected if k not in state]
    if missing or unexpected or shapes:
        parts = [f"{len(v)} {what}: {'; '.join(v[:5])}" for what, v in
                 (("missing", missing), ("unexpected", unexpected), ("of another shape", shapes)) if v]
        raise ValueError(f"the weights in {folder} do not fit {model_cls.__name__} with {dict(config_overrides)}:\n  "
                         + "\n  ".join(parts))
    model.load_state_dict(state, assign=True)  # the loaded tensors become the parameters: no second copy
    model.register_to_config(_name_or_path=folder if name_or_path is None else name_or_path)
    model.eval()  # as from_pretrained leaves it
    return model
