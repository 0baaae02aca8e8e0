"""What one evaluation episode is, and how to build its environment."""
from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["EvalTask", "libero_tasks", "make_task_env"]


@dataclass(frozen=True)
class EvalTask:
    """One evaluation episode.

    Args:
        suite: suite name (``libero_spatial`` ...).
        task_id: task index in the suite (LIBERO) or in the LIBERO-Plus suite list.
        benchmark: ``"libero"`` or ``"liberoplus"`` (or any name your
            ``env_fn`` understands).
        name: task name (for records).
        category: perturbation category (``None`` for clean LIBERO).
        episode: init-state index (LIBERO has 50 per task).
        seed: episode seed (env, hooks, policy RNG).
        options: JSON-serialisable extra options for ``env_fn`` (e.g.
            ``{"perturbations": [...]}``, ``{"max_steps": 50}``).

    Examples:
        >>> EvalTask("libero_goal", 3, episode=7).key
        'libero/libero_goal/3/-/7/0'
    """

    suite: str
    task_id: int
    benchmark: str = "libero"
    name: str = ""
    category: str | None = None
    episode: int = 0
    seed: int = 0
    options: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)

    @property
    def key(self) -> str:
        """Unique id of the episode inside a results file (used to resume)."""
        base = f"{self.benchmark}/{self.suite}/{self.task_id}/{self.category or '-'}/{self.episode}/{self.seed}"
        if self.options:
            base += "/" + json.dumps(self.options, sort_keys=True, separators=(",", ":"))
        return base

    def env_key(self) -> tuple:
        """Episodes with the same env key can share one environment instance."""
        return (self.benchmark, self.suite, self.task_id, self.category, json.dumps(self.options, sort_keys=True))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def libero_tasks(
    suites: Sequence[str] = ("libero_spatial", "libero_object", "libero_goal", "libero_10"),
    *,
    task_ids: Iterable[int] | None = None,
    episodes: int | Iterable[int] = 50,
    seed: int = 0,
    options: dict[str, Any] | None = None,
) -> list[EvalTask]:
    """The standard LIBERO protocol: every task x ``episodes`` init states.

    Examples:
        >>> tasks = libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=2)
        >>> [(t.task_id, t.episode, t.seed) for t in tasks]
        [(0, 0, 0), (0, 1, 1), (1, 0, 2), (1, 1, 3)]
    """
    episode_ids = list(range(episodes)) if isinstance(episodes, int) else list(episodes)
    out: list[EvalTask] = []
    for suite in suites:
        ids = list(task_ids) if task_ids is not None else list(range(90 if suite == "libero_90" else 10))
        for task_id in ids:
            for episode in episode_ids:
                out.append(
                    EvalTask(suite, int(task_id), episode=int(episode), seed=seed + len(out), options=dict(options or {}))
                )
    return out


def make_task_env(task: EvalTask, **env_options):
    """Default ``env_fn``: build the env of ``task``.

    ``task.options`` override ``env_options`` (both are forwarded to
    :func:`~nowwam.envs.make_libero_env` or
    :func:`~nowwam.envs.make_liberoplus_env`). ``options["perturbations"]``
    may hold perturbation specs (see :func:`nowwam.envs.perturbations.build_perturbations`).
    """
    kwargs = {**env_options, **task.options}
    if task.benchmark == "libero":
        from nowwam.envs.libero import make_libero_env
        from nowwam.envs.perturbations import build_perturbations

        specs = kwargs.pop("perturbations", ())
        hooks, pixel, other, build = build_perturbations(specs, seed=task.seed, with_build=True)
        return make_libero_env(
            task.suite,
            task.task_id,
            init_state_mode="fixed",
            init_state_id=task.episode,
            seed=task.seed,
            sim_hooks=[*kwargs.pop("sim_hooks", ()), *hooks],
            pixel_transforms=[*kwargs.pop("pixel_transforms", ()), *pixel],
            transforms=[*kwargs.pop("transforms", ()), *other],
            **build,
            **kwargs,
        )
    if task.benchmark == "liberoplus":
        from nowwam.envs.liberoplus import make_liberoplus_env

        return make_liberoplus_env(task.suite, task.name, seed=task.seed, **kwargs)
    raise ValueError(f"unknown benchmark {task.benchmark!r} (task {task.key}); pass your own env_fn")
