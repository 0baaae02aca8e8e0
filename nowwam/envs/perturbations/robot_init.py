"""Robot initial-joint perturbation (LIBERO-Plus "Robot init")."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nowwam.envs.perturbations._base import ModelPerturbation, check_level

__all__ = ["RobotInitPerturbation"]


class RobotInitPerturbation(ModelPerturbation):
    """Start the arm at ``default joints + magnitude * unit direction``.

    LIBERO-Plus: random unit direction x 0.1..0.5 rad (5 levels). Applied
    *after* the init state, so the stored state cannot undo it; objects keep
    their init-state poses.

    Args:
        level: 1..5 -> magnitude ``0.1 * level`` rad.
        magnitude: explicit magnitude (rad). direction: explicit 7-vector (normalised).
        seed: own parameter stream (default: the env's).

    Examples:
        >>> hook = RobotInitPerturbation(level=2, seed=0); hook.sample(None)
        >>> round(float(np.linalg.norm(hook.params["direction"])), 6), hook.params["magnitude"]
        (1.0, 0.2)
    """

    def __init__(self, level: int = 3, *, magnitude: float | None = None, direction: Sequence[float] | None = None, seed: int | None = None):
        super().__init__(seed)
        self.level = check_level(level)
        self.magnitude = magnitude
        if direction is not None:
            direction = np.asarray(direction, dtype=np.float64)
            if direction.shape != (7,) or not np.linalg.norm(direction) > 0:
                raise ValueError(f"direction must be a non-zero 7-vector, got {direction}")
        self.direction = direction

    def sample(self, rng) -> None:
        rng = self.rng(rng)
        direction = self.direction if self.direction is not None else rng.normal(size=7)
        direction = direction / np.linalg.norm(direction)
        self.params = {
            "magnitude": float(self.magnitude if self.magnitude is not None else 0.1 * self.level),
            "direction": [float(x) for x in direction],
        }

    def apply_state(self, env) -> None:
        robot = env.env.robots[0]
        qpos = np.asarray(robot.init_qpos) + self.params["magnitude"] * np.asarray(self.params["direction"])
        env.sim.data.qpos[robot._ref_joint_pos_indexes] = qpos
        env.sim.data.qvel[robot._ref_joint_vel_indexes] = 0.0
        env.sim.forward()
        self.params["qpos"] = [float(x) for x in qpos]
