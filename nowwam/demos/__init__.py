"""Scripted LIBERO demonstrations written in the LeRobot v2.x layout.

**Tutorial infrastructure, not part of the library API**: the tutorials' data
source when no recorded demonstrations are at hand. The library (``modules``,
``objectives``, ``data``, ``envs``, ``training``, ``eval``) never imports it.

:class:`PickPlaceExpert` solves "pick up X and place it in / on Y" tasks from
privileged simulator state; :func:`generate_demos` (CLI:
``python -m nowwam.demos.generate``) keeps the successful episodes and writes
them with :class:`nowwam.data.LeRobotWriter`. Needs LIBERO (``libero``,
``robosuite``, ``mujoco``) at call time only.

:mod:`nowwam.demos.robocasa_smoke` records a RoboCasa GR1 SMOKE dataset (hold
pose + small random joint motions through the bridge; not demonstrations).
"""
from nowwam.demos.scripted_expert import ExpertConfig, Phase, PickPlaceExpert, PickPlaceGoal, UnsupportedTaskError, parse_pick_place_goal

__all__ = [
    "EpisodeResult",
    "ExpertConfig",
    "GenerationReport",
    "LiberoTask",
    "Phase",
    "PickPlaceExpert",
    "PickPlaceGoal",
    "TaskSpec",
    "UnsupportedTaskError",
    "generate_demos",
    "parse_pick_place_goal",
    "run_episode",
]

_GENERATE = ("EpisodeResult", "GenerationReport", "LiberoTask", "TaskSpec", "generate_demos", "run_episode")


def __getattr__(name: str):
    # imported lazily so that `python -m nowwam.demos.generate` does not import the module twice
    if name in _GENERATE:
        from nowwam.demos import generate

        return getattr(generate, name)
    raise AttributeError(f"module 'nowwam.demos' has no attribute {name!r}")
