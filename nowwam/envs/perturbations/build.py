"""Build perturbations from JSON-able specs (what eval task options carry)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["CATEGORY_OF", "build_perturbations"]

#: spec ``type`` -> LIBERO-Plus category label used in eval records/tables
CATEGORY_OF = {
    "camera": "camera",
    "robot_init": "robot",
    "language": "language",
    "light": "light",
    "background": "background",
    "sensor_noise": "noise",
    "layout": "layout",
    "distractors": "layout",
}


def _registry() -> dict[str, tuple[str, type]]:
    from nowwam.envs.perturbations.background import BackgroundPerturbation
    from nowwam.envs.perturbations.camera import CameraPosePerturbation
    from nowwam.envs.perturbations.distractors import Distractors
    from nowwam.envs.perturbations.language import LanguagePerturbation
    from nowwam.envs.perturbations.layout import LayoutPerturbation
    from nowwam.envs.perturbations.light import LightPerturbation
    from nowwam.envs.perturbations.robot_init import RobotInitPerturbation
    from nowwam.envs.perturbations.sensor_noise import SensorNoise

    return {
        "camera": ("hook", CameraPosePerturbation),
        "robot_init": ("hook", RobotInitPerturbation),
        "light": ("hook", LightPerturbation),
        "background": ("hook", BackgroundPerturbation),
        "layout": ("hook", LayoutPerturbation),
        "sensor_noise": ("pixel", SensorNoise),
        "language": ("transform", LanguagePerturbation),
        "distractors": ("build", Distractors),
    }


def build_perturbations(specs: Sequence[dict[str, Any]], *, seed: int = 0, with_build: bool = False):
    """``[{"type": "camera", "level": 3, ...}, ...]`` -> ``(sim_hooks, pixel_transforms, transforms)``.

    With ``with_build=True`` a fourth item holds build options (``{"distractors": Distractors}``).

    Each spec's other keys are constructor kwargs; ``seed`` defaults to the
    episode seed (offset per spec so two perturbations do not share a stream).

    Examples:
        >>> hooks, pixel, other = build_perturbations([{"type": "camera", "level": 2}])
        >>> type(hooks[0]).__name__, pixel, other
        ('CameraPosePerturbation', [], [])
    """
    hooks, pixel, other, build = [], [], [], {}
    if not specs:
        return (hooks, pixel, other, build) if with_build else (hooks, pixel, other)
    registry = _registry()
    for index, spec in enumerate(specs):
        spec = dict(spec)
        kind = spec.pop("type", None)
        if kind not in registry:
            raise ValueError(f"unknown perturbation type {kind!r} in {spec}; known: {sorted(registry)}")
        spec.setdefault("seed", seed * 1000 + index)
        where, cls = registry[kind]
        if where == "build":
            build[kind] = cls(**spec)
        else:
            {"hook": hooks, "pixel": pixel, "transform": other}[where].append(cls(**spec))
    if build and not with_build:
        raise ValueError(f"{sorted(build)} change the model: call build_perturbations(..., with_build=True)")
    return (hooks, pixel, other, build) if with_build else (hooks, pixel, other)
