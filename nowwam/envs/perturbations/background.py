"""Background perturbation (LIBERO-Plus "Background"): table / floor / wall appearance."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nowwam.envs.perturbations._base import ModelPerturbation, check_level, raw_model

__all__ = ["BackgroundPerturbation", "background_materials"]

_RGB_ROLE = 1  # mjtTextureRole.mjTEXROLE_RGB


def background_materials(model, targets: Sequence[str] = ("table", "floor", "wall")) -> dict[str, list[int]]:
    """``{target: [material ids]}`` of the scene's table / floor / wall materials (objects excluded)."""
    import mujoco

    out: dict[str, list[int]] = {t: [] for t in targets}
    for mat in range(model.nmat):
        name = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MATERIAL, mat) or "").lower()
        if name.startswith("robot") or "_1_" in name or "_2_" in name:  # robot parts, task objects ("plate_1_model")
            continue
        for target in targets:
            if target in name:
                out[target].append(mat)
    return out


class BackgroundPerturbation(ModelPerturbation):
    """Re-texture and tint the table, floor and walls with textures already in the model.

    LIBERO-Plus swaps in new table textures and table+wall styles from its extra
    assets; offline, this draws for each target one of the installed scene
    textures (those of the floor, walls and table) and an RGBA tint of
    strength ``0.12*level``. Object and robot materials are never touched.

    Args:
        level: 1..5 (tint strength, and from level 2 texture swaps).
        targets: which of ``"table"``, ``"floor"``, ``"wall"`` to change.
        rgba: explicit tint applied to all targets.
        seed: own parameter stream (default: the env's).
    """

    fields = ("mat_rgba", "mat_texid")

    def __init__(self, level: int = 3, *, targets: Sequence[str] = ("table", "floor", "wall"), rgba: Sequence[float] | None = None, seed: int | None = None):
        super().__init__(seed)
        self.level = check_level(level)
        unknown = set(targets) - {"table", "floor", "wall"}
        if unknown:
            raise ValueError(f"unknown background targets {sorted(unknown)}; use table / floor / wall")
        self.targets = tuple(targets)
        self.rgba = None if rgba is None else np.asarray(rgba, dtype=np.float64)
        if self.rgba is not None and self.rgba.shape != (4,):
            raise ValueError(f"rgba must have 4 entries, got {rgba}")
        self._draw = None

    def sample(self, rng) -> None:
        # concrete texture ids need the model: draw raw numbers now, map them in apply_model
        rng = self.rng(rng)
        strength = 0.12 * self.level
        self._draw = {
            t: {"texture_u": float(rng.random()), "swap": bool(self.level >= 2 and rng.random() < 0.5 + 0.1 * self.level),
                "tint": (self.rgba if self.rgba is not None else np.append(np.clip(1 + rng.uniform(-strength, strength, 3), 0, 1.5), 1.0)).tolist()}
            for t in self.targets
        }
        self.params = {}

    def apply_model(self, env) -> None:
        model = raw_model(env)
        orig = self.originals(env)
        materials = background_materials(model, self.targets)
        pool = sorted({int(orig["mat_texid"][m, _RGB_ROLE]) for ms in materials.values() for m in ms if orig["mat_texid"][m, _RGB_ROLE] >= 0})
        for target, mats in materials.items():
            draw = self._draw[target]
            for mat in mats:
                texture = int(orig["mat_texid"][mat, _RGB_ROLE])
                if draw["swap"] and texture >= 0 and len(pool) > 1:
                    texture = pool[int(draw["texture_u"] * len(pool)) % len(pool)]
                    model.mat_texid[mat, _RGB_ROLE] = texture
                model.mat_rgba[mat] = np.clip(orig["mat_rgba"][mat] * np.asarray(draw["tint"]), 0, 1)
            self.params[target] = {"materials": mats, "texture": int(model.mat_texid[mats[0], _RGB_ROLE]) if mats else None, "tint": draw["tint"]}
