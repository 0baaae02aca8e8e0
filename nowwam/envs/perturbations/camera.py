"""Camera-pose perturbation (LIBERO-Plus "Camera")."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nowwam.envs.perturbations._base import ModelPerturbation, check_level, raw_model

__all__ = ["CameraPosePerturbation", "rotation_zy"]


def rotation_zy(yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """``Rz(yaw) @ Ry(tilt)`` as a 3x3 matrix.

    Examples:
        >>> np.round(rotation_zy(90, 0) @ np.array([1.0, 0, 0]), 6)
        array([0., 1., 0.])
    """
    yaw, tilt = np.deg2rad(yaw_deg), np.deg2rad(tilt_deg)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    ry = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
    return rz @ ry


class CameraPosePerturbation(ModelPerturbation):
    """Move a world-frame camera around a pivot: yaw about z, tilt about y, distance scale.

    LIBERO-Plus: yaw up to +-75 deg, tilt 0 or 15 deg about y through the pivot
    (0, 0, 0.8), distance scale 1.15-2.0. Here ``level`` 1..5 draws
    ``yaw ~ U(-15*level, 15*level)``, ``tilt`` in {0, 15} (level >= 2),
    ``distance_scale ~ U(1, 1 + 0.2*level)``; explicit values override draws.
    Only the camera moves: the wrist camera, the robot and the scene are untouched.

    Args:
        level: 1..5.
        yaw / tilt: degrees; distance_scale: factor from the pivot.
        camera: camera name. pivot: rotation centre (world frame).
        seed: own parameter stream (default: the env's).

    Examples:
        >>> hook = CameraPosePerturbation(level=5, seed=0)
        >>> hook.sample(None); abs(hook.params["yaw"]) <= 75 and 1.0 <= hook.params["distance_scale"] <= 2.0
        True
    """

    fields = ("cam_pos", "cam_quat")

    def __init__(
        self,
        level: int = 3,
        *,
        yaw: float | None = None,
        tilt: float | None = None,
        distance_scale: float | None = None,
        camera: str = "agentview",
        pivot: Sequence[float] = (0.0, 0.0, 0.8),
        seed: int | None = None,
    ):
        super().__init__(seed)
        self.level = check_level(level)
        if distance_scale is not None and distance_scale <= 0:
            raise ValueError(f"distance_scale must be > 0, got {distance_scale}")
        self.yaw, self.tilt, self.distance_scale = yaw, tilt, distance_scale
        self.camera = camera
        self.pivot = np.asarray(pivot, dtype=np.float64)

    def sample(self, rng) -> None:
        rng = self.rng(rng)
        span = 15.0 * self.level
        self.params = {
            "yaw": float(self.yaw if self.yaw is not None else rng.uniform(-span, span)),
            "tilt": float(self.tilt if self.tilt is not None else (15.0 * (rng.random() < 0.5) if self.level >= 2 else 0.0)),
            "distance_scale": float(self.distance_scale if self.distance_scale is not None else rng.uniform(1.0, 1.0 + 0.2 * self.level)),
        }

    def apply_model(self, env) -> None:
        import mujoco

        model = raw_model(env)
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera)
        if cam < 0:
            raise ValueError(f"no camera named {self.camera!r} in the model")
        if model.cam_bodyid[cam] != 0:
            raise ValueError(f"camera {self.camera!r} is attached to a body; only world-frame cameras can orbit the pivot")
        orig = self.originals(env)
        rot = rotation_zy(self.params["yaw"], self.params["tilt"])
        model.cam_pos[cam] = self.pivot + self.params["distance_scale"] * rot @ (orig["cam_pos"][cam] - self.pivot)
        quat_rot = np.zeros(4)
        mujoco.mju_mat2Quat(quat_rot, rot.reshape(-1))
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, quat_rot, orig["cam_quat"][cam])
        model.cam_quat[cam] = quat
        self.params["cam_pos"] = [float(x) for x in model.cam_pos[cam]]
