"""The trainer's own state in a checkpoint: what it holds, how the RNG states are stored, the check before a resume.

Every block is plain tensors and containers, so a checkpoint loads with
``torch.load(weights_only=True)``. :func:`check_resume_state` runs before a
checkpoint is chosen to resume from: a file that loads but holds a broken
block (RNG states, sampler position, step, scheduler) is skipped and
quarantined like a corrupt file, instead of stopping the resume half-way with
a raw error.
"""
from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

from nowwam.training.checkpoint_io import CheckpointError

__all__ = ["STATE_KEYS", "SHARDED_STATE_KEYS", "rng_state", "set_rng_state", "check_resume_state", "plain"]

#: what a checkpoint must hold to resume from it (a sharded one keeps "loss" and "optimizer" in its DCP files)
STATE_KEYS = ("step", "config", "loss", "optimizer", "scheduler", "rng")
SHARDED_STATE_KEYS = ("step", "config", "scheduler", "rng")


def rng_state() -> dict[str, Any]:
    """This process's torch / numpy / python / CUDA RNG states, as tensors and plain containers.

    Examples:
        >>> state = rng_state(); a = torch.rand(1); set_rng_state(state); torch.equal(a, torch.rand(1))
        True
    """
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"name": name, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def set_rng_state(rng: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned (or an older checkpoint's numpy tuple)."""
    torch.set_rng_state(rng["torch"])
    np.random.set_state(_numpy_state(rng["numpy"]))
    random.setstate(_as_tuples(rng["python"]))
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def _numpy_state(state: dict[str, Any] | tuple) -> tuple:
    if isinstance(state, tuple):  # checkpoints written before the RNG states were stored as tensors
        return state
    keys = state["keys"].numpy().astype(np.uint32)
    return state["name"], keys, state["pos"], state["has_gauss"], state["cached_gaussian"]


def _as_tuples(x: Any) -> Any:
    return tuple(_as_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def plain(x: Any) -> Any:
    """Tuples as lists, so a value compares equal to itself after a save/load round trip.

    Examples:
        >>> plain({"a": (1, (2, 3))})
        {'a': [1, [2, 3]]}
    """
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    return [plain(v) for v in x] if isinstance(x, (list, tuple)) else x


def check_resume_state(state: dict[str, Any], *, sampler: Any = None) -> None:
    """Raise :class:`CheckpointError` naming the block if ``state`` cannot be resumed from.

    Each RNG state is applied to a throw-away generator (so nothing global
    changes); the sampler block is loaded into a fresh sampler of the same
    kind when that kind is :class:`~nowwam.training.EpochShuffleSampler`, and
    must be a mapping otherwise.

    Examples:
        >>> check_resume_state({"step": 1, "config": {}, "scheduler": {}, "rng": {"torch": torch.zeros(3)},
        ...                     "sharded_checkpoint": "x"})
        Traceback (most recent call last):
        ...
        nowwam.training.checkpoint_io.CheckpointError: the checkpoint's rng.torch block is broken: ...
    """
    need = SHARDED_STATE_KEYS if state.get("sharded_checkpoint") else STATE_KEYS
    missing = [k for k in need if k not in state]
    if missing:
        raise CheckpointError(f"not a trainer checkpoint: it lacks {missing} (has {sorted(map(str, state))})")
    _expect(isinstance(state["config"], dict), "config", "not a mapping")
    _expect(isinstance(state["step"], int) and state["step"] >= 0, "step", f"{state['step']!r} is not a step")
    _expect(isinstance(state["scheduler"], dict), "scheduler", "not a mapping")
    _expect(isinstance(state.get("extra", {}), dict), "extra", "not a mapping")
    rng = state["rng"]
    _expect(isinstance(rng, dict), "rng", f"a {type(rng).__name__}, not a mapping")
    _try(lambda: torch.Generator().set_state(rng["torch"]), rng, "torch")
    _try(lambda: np.random.RandomState().set_state(_numpy_state(rng["numpy"])), rng, "numpy")
    _try(lambda: random.Random().setstate(_as_tuples(rng["python"])), rng, "python")
    cuda = rng.get("cuda")
    _expect(cuda is None or (isinstance(cuda, (list, tuple)) and all(
        isinstance(t, torch.Tensor) and t.dtype == torch.uint8 for t in cuda)), "rng.cuda", "not CUDA RNG states")
    block = state.get("sampler")
    if block is not None and sampler is not None:
        from nowwam.training.sampler import EpochShuffleSampler  # noqa: PLC0415

        _expect(isinstance(block, dict), "sampler", f"a {type(block).__name__}, not a mapping")
        if isinstance(sampler, EpochShuffleSampler):
            try:
                probe = EpochShuffleSampler()
                probe.load_state_dict(block)
                if probe.draws < 0:
                    raise ValueError(f"draws={probe.draws} < 0")
            except (KeyError, TypeError, ValueError) as err:
                raise CheckpointError(f"the checkpoint's sampler block is broken: {err!r} in {block!r}") from err


def _expect(ok: bool, block: str, why: str) -> None:
    if not ok:
        raise CheckpointError(f"the checkpoint's {block} block is broken: {why}")


def _try(apply, rng: dict[str, Any], name: str) -> None:
    if name not in rng:  # absent blocks are left alone (the trainer asks for them when it restores)
        return
    try:
        apply()
    except Exception as err:  # noqa: BLE001 - any failure to apply the state means the block is broken
        raise CheckpointError(f"the checkpoint's rng.{name} block is broken: {err!r}") from err
