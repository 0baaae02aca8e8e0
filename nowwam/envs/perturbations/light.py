"""Lighting perturbation (LIBERO-Plus "Light"): direction, colour, intensity, shadows."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nowwam.envs.perturbations._base import ModelPerturbation, check_level, raw_model

__all__ = ["LightPerturbation"]


def _rotate(vector: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return (vector * np.cos(angle) + np.cross(axis, vector) * np.sin(angle)
            + axis * np.dot(axis, vector) * (1 - np.cos(angle)))


class LightPerturbation(ModelPerturbation):
    """Change every MuJoCo light's direction, colour, intensity and shadow casting.

    ``level`` 1..5 draws: a tilt of the light directions by ``U(0, 12*level)``
    deg about a random horizontal axis, an intensity factor
    ``U(1 - 0.12*level, 1 + 0.12*level)``, a per-channel colour tint within
    ``+-0.08*level`` and, with probability ``0.15*level``, flipped shadows.
    Explicit arguments override the draws. Only light fields change.

    Examples:
        >>> hook = LightPerturbation(level=1, intensity=0.5, seed=0); hook.sample(None)
        >>> hook.params["intensity"]
        0.5
    """

    fields = ("light_dir", "light_diffuse", "light_specular", "light_ambient", "light_castshadow")

    def __init__(
        self,
        level: int = 3,
        *,
        tilt_deg: float | None = None,
        intensity: float | None = None,
        color: Sequence[float] | None = None,
        shadows: bool | None = None,
        seed: int | None = None,
    ):
        super().__init__(seed)
        self.level = check_level(level)
        if intensity is not None and intensity < 0:
            raise ValueError(f"intensity must be >= 0, got {intensity}")
        self.tilt_deg, self.intensity, self.shadows = tilt_deg, intensity, shadows
        self.color = None if color is None else np.asarray(color, dtype=np.float64)
        if self.color is not None and self.color.shape != (3,):
            raise ValueError(f"color must be an RGB triple, got {color}")

    def sample(self, rng) -> None:
        rng = self.rng(rng)
        L = self.level
        axis_angle = rng.uniform(0, 2 * np.pi)
        self.params = {
            "tilt_deg": float(self.tilt_deg if self.tilt_deg is not None else rng.uniform(0, 12.0 * L)),
            "axis": [float(np.cos(axis_angle)), float(np.sin(axis_angle)), 0.0],
            "intensity": float(self.intensity if self.intensity is not None else rng.uniform(1 - 0.12 * L, 1 + 0.12 * L)),
            "color": [float(c) for c in (self.color if self.color is not None else 1 + rng.uniform(-0.08 * L, 0.08 * L, 3))],
            "flip_shadows": bool((not self.shadows) if self.shadows is not None else rng.random() < 0.15 * L),
        }
        if self.shadows is not None:
            self.params["shadows"] = bool(self.shadows)

    def apply_model(self, env) -> None:
        model = raw_model(env)
        orig = self.originals(env)
        p = self.params
        angle = np.deg2rad(p["tilt_deg"])
        axis = np.asarray(p["axis"])
        scale = p["intensity"] * np.asarray(p["color"])
        for i in range(model.nlight):
            direction = _rotate(orig["light_dir"][i], axis, angle)
            model.light_dir[i] = direction / np.linalg.norm(direction)
            model.light_diffuse[i] = np.clip(orig["light_diffuse"][i] * scale, 0, 1)
            model.light_specular[i] = np.clip(orig["light_specular"][i] * scale, 0, 1)
            model.light_ambient[i] = np.clip(orig["light_ambient"][i] * scale, 0, 1)
            if "shadows" in p:
                model.light_castshadow[i] = int(p["shadows"])
            elif p["flip_shadows"]:
                model.light_castshadow[i] = 1 - int(orig["light_castshadow"][i])
