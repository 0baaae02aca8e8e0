"""RoboCasa GR1 tabletop: 24 tasks x 50 seeded episodes, one rate per task."""
from __future__ import annotations

from typing import Any

from nowwam.eval.benchmarks.base import Benchmark, EvalChoices, spell_ranges

__all__ = ["ROBOCASA", "ROBOCASA_MAX_EPISODES", "ROBOCASA_MAX_SEED", "ROBOCASA_RENDER_SIZE"]

#: any seed is an episode, so what is bounded is how many per task (24 tasks x 720 steps each)
ROBOCASA_MAX_EPISODES = 10_000
#: the largest episode index (its reset seed, also the policy's), within every RNG's seed range
ROBOCASA_MAX_SEED = 2**31 - 1

#: RoboCasa renders at 256 and centre-crops 224 whatever the policy reads
ROBOCASA_RENDER_SIZE = 256


def _env_options(bench: Benchmark, choices: EvalChoices) -> dict[str, Any]:
    bench.protocol(choices.protocol)  # refuses one: RoboCasa has its own episode
    if not choices.reflections:
        raise ValueError("--no-reflections applies to LIBERO / LIBERO-Plus only")
    render = bench.render_size(choices.image_size, choices.render_size)
    crop = choices.crop_size if choices.crop_size is not None else (224 if render >= 224 else None)
    if crop is not None and crop > render:
        raise ValueError(f"--crop-size {crop} must be <= --render-size {render}")
    return {"max_steps": "standard" if choices.max_steps is None else choices.max_steps,
            "settle_steps": 0 if choices.settle_steps is None else choices.settle_steps,
            "image_size": int(choices.image_size), "render_size": render, "crop_size": crop}


def _check(*, tasks=None, categories=None, limit=None, task_ids=None, **_: Any) -> None:
    from nowwam.envs.robocasa.tasks import resolve_task

    for flag, value in (("categories", categories), ("limit", limit), ("task_ids", task_ids)):
        if value is not None:
            raise ValueError(f"--{flag.replace('_', '-')} does not apply to --benchmark robocasa (use --tasks)")
    for name in tasks or ():
        try:
            resolve_task(name, strict=not name.startswith("gr1_unified/"))
        except ValueError as err:
            raise ValueError(f"--tasks: {err}") from None


def _check_init_states(ranges) -> None:
    """Episode ``k`` resets with seed ``k``: seeds in range, at most :data:`ROBOCASA_MAX_EPISODES` distinct per task."""
    bad = [r for r in ranges if r.stop - 1 > ROBOCASA_MAX_SEED]
    if bad:
        raise ValueError(f"--init-states {spell_ranges(bad)}: RoboCasa episode seeds are 0..{ROBOCASA_MAX_SEED}")
    covered, end = 0, 0  # the distinct indices, counted over the merged ranges (sorted by start)
    for r in sorted(ranges, key=lambda r: r.start):
        covered += max(0, r.stop - max(r.start, end))
        end = max(end, r.stop)
    if covered > ROBOCASA_MAX_EPISODES:
        raise ValueError(f"--init-states {spell_ranges(sorted(ranges, key=lambda r: r.start))}: {covered} RoboCasa "
                         f"episodes per task, more than {ROBOCASA_MAX_EPISODES} (the protocol runs 50)")


def _list(*, tasks=None, episodes=None, init_states=None, seed=0, **_: Any) -> tuple[list, list]:
    from nowwam.eval.tasks import robocasa_tasks

    chosen = init_states if init_states is not None else (episodes or 50)
    return robocasa_tasks(tasks, episodes=chosen, seed=seed), []


def _robocasa_suites() -> dict[str, int]:
    from nowwam.envs.robocasa.tasks import ROBOCASA_TASKS, SUITE

    return {SUITE: len(ROBOCASA_TASKS)}


ROBOCASA = Benchmark(
    name="robocasa",
    suites=_robocasa_suites(),
    default_suites=tuple(_robocasa_suites()),
    init_states=50,
    categories=(),
    metric="per_task",
    protocols=(),
    default_protocol=None,
    task_strings=(),
    default_task_string=None,
    list_tasks=_list,
    check_selection=_check,
    render_rule=lambda image_size: ROBOCASA_RENDER_SIZE,
    env_options_fn=_env_options,
    libero_gripper=False,
    render_flags=False,
    init_state_rule=_check_init_states,
)
