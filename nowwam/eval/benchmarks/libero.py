"""LIBERO: 4 (+ libero_90) suites x their tasks x 50 stored init states, one rate per suite."""
from __future__ import annotations

from typing import Any

from nowwam.eval.benchmarks.base import Benchmark, EvalChoices, spell_ranges
from nowwam.eval.tasks import LIBERO_INIT_STATES, LIBERO_SUITES, libero_tasks

__all__ = ["LIBERO", "LIBERO_RENDER_SIZE", "libero_env_options", "libero_render_size"]

#: the size LIBERO (and the LeRobot datasets, and the authors' rollout) renders at before downsampling to 224
LIBERO_RENDER_SIZE = 256


def libero_render_size(image_size: int) -> int:
    """256 for a 224-px policy (rendered, then resized, as the authors do), the image size itself otherwise.

    Examples:
        >>> libero_render_size(224), libero_render_size(64)
        (256, 64)
    """
    return LIBERO_RENDER_SIZE if int(image_size) == 224 else int(image_size)


def libero_env_options(bench: Benchmark, choices: EvalChoices) -> dict[str, Any]:
    """Env options of a LIBERO episode: the protocol's settle steps and step limits, the sizes, the render flags."""
    from nowwam.envs.protocol import EVAL_PROTOCOLS

    if choices.crop_size is not None:
        raise ValueError("--crop-size applies to --benchmark robocasa only")
    protocol = EVAL_PROTOCOLS[bench.protocol(choices.protocol)]
    out = {
        "max_steps": protocol["max_steps"] if choices.max_steps is None else choices.max_steps,
        "settle_steps": protocol["settle_steps"] if choices.settle_steps is None else choices.settle_steps,
        "image_size": int(choices.image_size),
        "render_size": bench.render_size(choices.image_size, choices.render_size),
    }
    if not choices.reflections:  # the default flags are no option at all (older records stay comparable)
        from nowwam.envs.sim_hooks import RenderOptions

        out["render"] = RenderOptions(reflections=False)
    return out


def _check(*, suites=(), task_ids=None, tasks=None, categories=None, limit=None, **_: Any) -> None:
    if tasks is not None:
        raise ValueError("--tasks applies to --benchmark robocasa only")
    bad = [s for s in suites if s not in LIBERO_SUITES]
    if bad:
        raise ValueError(f"--suites: unknown libero suite(s) {bad}; choose from {', '.join(LIBERO_SUITES)}")
    for flag, value in (("categories", categories), ("limit", limit)):
        if value is not None:
            raise ValueError(f"--{flag} applies to --benchmark liberoplus only")
    for suite in suites:
        out = [t for t in task_ids or () if t >= LIBERO_SUITES[suite]]
        if out:
            raise ValueError(f"--task-ids {out} out of range for {suite} (0..{LIBERO_SUITES[suite] - 1})")


def _check_init_states(ranges) -> None:
    bad = [r for r in ranges if r.stop > LIBERO_INIT_STATES]
    if bad:
        raise ValueError(f"--init-states {spell_ranges(bad)}: LIBERO stores {LIBERO_INIT_STATES} init states per task "
                         f"(0..{LIBERO_INIT_STATES - 1})")


def _list(*, suites, task_ids=None, episodes=None, init_states=None, seed=0, **_: Any) -> tuple[list, list]:
    chosen = init_states if init_states is not None else (episodes or LIBERO_INIT_STATES)
    return libero_tasks(suites, task_ids=task_ids, episodes=chosen, seed=seed), []


LIBERO = Benchmark(
    name="libero",
    suites=LIBERO_SUITES,
    default_suites=("libero_spatial", "libero_object", "libero_goal", "libero_10"),
    init_states=LIBERO_INIT_STATES,
    categories=(),
    metric="per_category",  # one "Clean" column per suite
    protocols=("standard", "long"),
    default_protocol="standard",
    task_strings=(),
    default_task_string=None,
    list_tasks=_list,
    check_selection=_check,
    render_rule=libero_render_size,
    env_options_fn=libero_env_options,
    init_state_rule=_check_init_states,
)
