"""Shared helpers of the simulator perturbations."""
from __future__ import annotations

import numpy as np

from nowwam.envs.sim_hooks import SimHook

__all__ = ["ModelPerturbation", "check_level", "raw_model"]


def check_level(level: int, high: int = 5) -> int:
    if not isinstance(level, (int, np.integer)) or not 1 <= level <= high:
        raise ValueError(f"level must be an int in 1..{high}, got {level!r}")
    return int(level)


def raw_model(env):
    """The ``mujoco.MjModel`` behind a LIBERO ``ControlEnv``."""
    model = env.sim.model
    return getattr(model, "_model", model)


class ModelPerturbation(SimHook):
    """A hook that edits model fields relative to their *unperturbed* values.

    With ``hard_reset=True`` LIBERO rebuilds the model on every reset; with
    ``hard_reset=False`` it keeps it, so edits must not compound: the original
    values are snapshotted once per model instance.

    Args:
        seed: own parameter stream; ``None`` uses the env's (seeded by ``env.set_seed``).
    """

    fields: tuple[str, ...] = ()

    def __init__(self, seed: int | None = None) -> None:
        super().__init__()
        self._own_rng = None if seed is None else np.random.default_rng(seed)
        self._orig: dict[str, np.ndarray] = {}
        self._orig_model: int | None = None

    def rng(self, env_rng: np.random.Generator) -> np.random.Generator:
        return self._own_rng if self._own_rng is not None else env_rng

    def originals(self, env) -> dict[str, np.ndarray]:
        model = raw_model(env)
        if self._orig_model != id(model):
            self._orig = {name: np.array(getattr(model, name), copy=True) for name in self.fields}
            self._orig_model = id(model)
        return self._orig
