"""Layout perturbation (LIBERO-Plus "Layout", moved-object part): shift object placements."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nowwam.envs.perturbations._base import ModelPerturbation, check_level

__all__ = ["LayoutPerturbation"]


class LayoutPerturbation(ModelPerturbation):
    """Shift the free objects of the task on the table plane after the init state.

    ``level`` 1..5 shifts each object by ``U(0.5, 1) * 0.02 * level`` m in a
    random direction (LIBERO-Plus' moved-target levels span a few cm). Fixtures
    (cabinets, stoves), the robot and the cameras stay put.

    Args:
        level: 1..5. objects: object names to move (default: all free objects).
        max_shift: explicit maximum shift in metres.
        seed: own parameter stream (default: the env's).

    Note:
        Adding *distractor* objects (the other half of LIBERO-Plus Layout)
        changes the MJCF model: see :class:`~nowwam.envs.perturbations.distractors.Distractors`.
    """

    def __init__(self, level: int = 3, *, objects: Sequence[str] | None = None, max_shift: float | None = None, seed: int | None = None):
        super().__init__(seed)
        self.level = check_level(level)
        self.objects = None if objects is None else tuple(objects)
        if max_shift is not None and max_shift < 0:
            raise ValueError(f"max_shift must be >= 0, got {max_shift}")
        self.max_shift = max_shift
        self._draw: list[tuple[float, float]] = []

    def sample(self, rng) -> None:
        rng = self.rng(rng)
        self._draw = [(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0.5, 1.0))) for _ in range(64)]
        self.params = {}

    def apply_state(self, env) -> None:
        robosuite_env = env.env
        names = self.objects if self.objects is not None else tuple(robosuite_env.objects_dict)
        unknown = [n for n in names if n not in robosuite_env.objects_dict]
        if unknown:
            raise ValueError(f"no objects {unknown} in this task; it has {sorted(robosuite_env.objects_dict)}")
        limit = self.max_shift if self.max_shift is not None else 0.02 * self.level
        sim = env.sim
        shifts = {}
        for index, name in enumerate(names):
            joints = robosuite_env.objects_dict[name].joints
            if not joints:
                continue
            address = sim.model.get_joint_qpos_addr(joints[-1])
            start = address[0] if isinstance(address, tuple) else address
            angle, radius = self._draw[index % len(self._draw)]
            offset = limit * radius * np.array([np.cos(angle), np.sin(angle)])
            sim.data.qpos[start : start + 2] += offset
            shifts[name] = [float(x) for x in offset]
        sim.forward()
        self.params = {"shifts": shifts}
