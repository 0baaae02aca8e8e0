"""LIBERO-Plus: 10,030 perturbed LIBERO tasks in 7 categories, one trial each, one rate per suite x category."""
from __future__ import annotations

from typing import Any

from nowwam.envs.liberoplus import ROLLOUTS
from nowwam.envs.liberoplus.tasks import CATEGORIES, LIBEROPLUS_SUITES
from nowwam.eval.benchmarks.base import Benchmark, EvalChoices
from nowwam.eval.benchmarks.libero import LIBERO_RENDER_SIZE, libero_env_options

__all__ = ["CATEGORY_HEADERS", "LIBERO_PLUS"]

#: the column header of each category (the canonical list is :data:`nowwam.envs.liberoplus.CATEGORIES`)
CATEGORY_HEADERS = {"camera": "Camera", "robot": "Robot", "language": "Lang.", "light": "Light",
                    "background": "Bkg.", "noise": "Noise", "layout": "Layout"}


def liberoplus_render_size(image_size: int) -> int:
    """Always 256: LIBERO-Plus's noise (fog, glass blur) is written for 256 x 256 frames; the env resizes after.

    Examples:
        >>> liberoplus_render_size(64), liberoplus_render_size(224)
        (256, 256)
    """
    return LIBERO_RENDER_SIZE


def _env_options(bench: Benchmark, choices: EvalChoices) -> dict[str, Any]:
    from nowwam.eval.tasks import liberoplus_rollout

    out = libero_env_options(bench, choices)
    # how an episode starts: the protocol's rollout unless named (long: the authors' stored state)
    out["rollout"] = choices.rollout or liberoplus_rollout(bench.protocol(choices.protocol))
    out["task_string"] = bench.task_string(choices.task_string)
    return out


def _check(*, suites=(), task_ids=None, tasks=None, categories=None, **_: Any) -> None:
    if tasks is not None:
        raise ValueError("--tasks applies to --benchmark robocasa only")
    bad = [s for s in suites if s not in LIBEROPLUS_SUITES]
    if bad:
        raise ValueError(f"--suites: unknown liberoplus suite(s) {bad}; choose from {', '.join(LIBEROPLUS_SUITES)}")
    if task_ids is not None:
        raise ValueError("--task-ids applies to --benchmark libero; use --categories / --limit for liberoplus")
    bad = [c for c in categories or () if c.lower() not in CATEGORIES]
    if bad:
        raise ValueError(f"--categories: unknown {bad}; choose from {', '.join(CATEGORIES)}")


def _list(*, suites, categories=None, runnable_only=False, limit=None, seed=0, **_: Any) -> tuple[list, list]:
    from nowwam.eval.tasks import liberoplus_eval_tasks

    skipped: list = []  # runnable_only: a record per task left out, for the table
    tasks = liberoplus_eval_tasks(suites=suites, categories=categories, runnable_only=runnable_only, limit=limit,
                                  seed=seed, skipped=skipped)
    return tasks, skipped


LIBERO_PLUS = Benchmark(
    name="liberoplus",
    suites={suite: 0 for suite in LIBEROPLUS_SUITES},  # tasks are named per category, not counted per suite
    default_suites=LIBEROPLUS_SUITES,
    init_states=1,
    categories=tuple((label, CATEGORY_HEADERS[label]) for label in CATEGORIES),
    metric="per_category",
    protocols=("standard", "long"),
    default_protocol="standard",
    task_strings=("stripped", "verbatim"),
    default_task_string="stripped",
    list_tasks=_list,
    check_selection=_check,
    render_rule=liberoplus_render_size,
    env_options_fn=_env_options,
    rollouts=ROLLOUTS,
)
