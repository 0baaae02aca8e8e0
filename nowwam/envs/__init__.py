"""LIBERO / LIBERO-Plus TorchRL environments, observation transforms and perturbations.

Nothing here imports ``libero`` until an environment is built, so the package
imports in environments without the simulator. RoboCasa GR1 tabletop envs live
in :mod:`nowwam.envs.robocasa` (simulated in another interpreter through
:mod:`nowwam.envs.bridge`).
"""
from nowwam.envs._mujoco_gl import ensure_headless_gl
from nowwam.envs.chunked import for_chunked_policy, for_chunked_policy_of
from nowwam.envs.image import ResizeImages, SideBySideImages, resize_uint8
from nowwam.envs.libero import (
    LIBERO_SUITES,
    STEP_LIMITS,
    HookedLiberoEnv,
    libero_task_count,
    make_libero_env,
    step_limit,
)
from nowwam.envs.liberoplus import (
    CATEGORIES,
    LiberoPlusTask,
    configure_liberoplus_assets,
    liberoplus_protocol,
    make_liberoplus_env,
    missing_assets,
    runnable_tasks,
    task_instruction,
)
from nowwam.envs.paths import ASSETS_ENV_VAR, MissingAssetsError, configure_libero_paths, default_libero_paths
from nowwam.envs.perturbations import build_perturbations
from nowwam.envs.perturbations.background import BackgroundPerturbation
from nowwam.envs.perturbations.camera import CameraPosePerturbation
from nowwam.envs.perturbations.distractors import Distractors
from nowwam.envs.perturbations.language import LanguagePerturbation
from nowwam.envs.perturbations.layout import LayoutPerturbation
from nowwam.envs.perturbations.light import LightPerturbation
from nowwam.envs.perturbations.robot_init import RobotInitPerturbation
from nowwam.envs.perturbations.sensor_noise import SensorNoise
from nowwam.envs.frame_gate import FrameGate, schedule_frame_reads
from nowwam.envs.sim_hooks import HookedSimEnv, RenderOptions, SimHook
from nowwam.envs.state import EEFQuatToAxisAngle, quat_xyzw_to_axis_angle

__all__ = [
    "ASSETS_ENV_VAR",
    "BackgroundPerturbation",
    "CATEGORIES",
    "CameraPosePerturbation",
    "Distractors",
    "LanguagePerturbation",
    "LayoutPerturbation",
    "LiberoPlusTask",
    "LightPerturbation",
    "MissingAssetsError",
    "RobotInitPerturbation",
    "SensorNoise",
    "build_perturbations",
    "configure_liberoplus_assets",
    "liberoplus_protocol",
    "make_liberoplus_env",
    "missing_assets",
    "runnable_tasks",
    "task_instruction",
    "EEFQuatToAxisAngle",
    "HookedLiberoEnv",
    "HookedSimEnv",
    "LIBERO_SUITES",
    "RenderOptions",
    "ResizeImages",
    "STEP_LIMITS",
    "SideBySideImages",
    "SimHook",
    "configure_libero_paths",
    "default_libero_paths",
    "ensure_headless_gl",
    "libero_task_count",
    "make_libero_env",
    "quat_xyzw_to_axis_angle",
    "resize_uint8",
    "step_limit",
    "FrameGate",
    "schedule_frame_reads",
    "for_chunked_policy",
    "for_chunked_policy_of",
]
