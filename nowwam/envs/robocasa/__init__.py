"""RoboCasa GR1 tabletop (24 tasks) as TorchRL envs through a simulator bridge.

Nothing here imports RoboCasa: it runs in a separate interpreter (see
:mod:`nowwam.envs.robocasa.env`, :mod:`nowwam.envs.robocasa.settings`,
:mod:`nowwam.envs.robocasa.assets`, :mod:`nowwam.envs.robocasa.venv`).
"""
from nowwam.envs.robocasa.assets import MissingRoboCasaAssetsError, check_assets, generate_stand_in_assets
from nowwam.envs.robocasa.env import RoboCasaGR1Env, make_robocasa_env
from nowwam.envs.robocasa.settings import (
    ASSETS_ENV_VAR,
    PYTHON_ENV_VAR,
    VENV_ENV_VAR,
    default_venv,
    robocasa_assets,
    robocasa_python,
)
from nowwam.envs.robocasa.tasks import EPISODES, MAX_STEPS, ROBOCASA_TASKS, SUITE, gym_id, resolve_task

__all__ = [
    "ASSETS_ENV_VAR",
    "EPISODES",
    "MAX_STEPS",
    "MissingRoboCasaAssetsError",
    "PYTHON_ENV_VAR",
    "ROBOCASA_TASKS",
    "RoboCasaGR1Env",
    "SUITE",
    "VENV_ENV_VAR",
    "check_assets",
    "default_venv",
    "generate_stand_in_assets",
    "gym_id",
    "make_robocasa_env",
    "resolve_task",
    "robocasa_assets",
    "robocasa_python",
]
