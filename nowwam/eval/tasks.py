"""What one evaluation episode is, and how to build its environment."""
from __future__ import annotations

import hashlib
import json
import os
import re
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from nowwam._hints import did_you_mean

__all__ = [
    "LIBERO_SUITES",
    "LIBEROPLUS_ROLLOUT_OF_PROTOCOL",
    "EvalTask",
    "episode_file_name",
    "episode_seed",
    "libero_tasks",
    "liberoplus_eval_tasks",
    "liberoplus_rollout",
    "make_task_env",
    "reused_training_states",
    "robocasa_tasks",
]

#: LIBERO suites and their number of tasks.
LIBERO_SUITES = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
#: Init states LIBERO stores per task.
LIBERO_INIT_STATES = 50
#: How a LIBERO-Plus episode starts under each ``eval.protocol`` (:data:`nowwam.envs.liberoplus.ROLLOUTS`):
#: the long protocol is the authors' rollout (a robot-init task's stored base state undoes its perturbed
#: robot pose); the standard one keeps the perturbed pose, which is what the Robot category is meant to test.
LIBEROPLUS_ROLLOUT_OF_PROTOCOL = {"long": "stored_state", "standard": "perturbed_robot"}


def liberoplus_rollout(protocol: str) -> str:
    """The LIBERO-Plus rollout of an evaluation protocol (old protocol names accepted).

    Examples:
        >>> liberoplus_rollout("long"), liberoplus_rollout("standard")
        ('stored_state', 'perturbed_robot')
    """
    from nowwam.envs.protocol import RENAMED_PROTOCOLS
    from nowwam.renamed import renamed_value

    protocol = renamed_value(protocol, RENAMED_PROTOCOLS, "eval.protocol")
    if protocol not in LIBEROPLUS_ROLLOUT_OF_PROTOCOL:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; expected one of {sorted(LIBEROPLUS_ROLLOUT_OF_PROTOCOL)}")
    return LIBEROPLUS_ROLLOUT_OF_PROTOCOL[protocol]


def episode_seed(base: int, suite: str, task: str | int, episode: int) -> int:
    """The seed of one episode: a function of what defines it, not of its position in a list.

    Adding a suite or a task to an evaluation leaves every other episode's seed
    (and so its key and its recorded result) unchanged.

    Examples:
        >>> episode_seed(0, "libero_goal", 3, 7) == episode_seed(0, "libero_goal", 3, 7)
        True
        >>> episode_seed(0, "libero_goal", 3, 7) != episode_seed(0, "libero_goal", 3, 8)
        True
    """
    return (int(base) + zlib.crc32(f"{suite}/{task}/{int(episode)}".encode())) % (2**31)


def _field(text: str) -> str:
    # "/" separates a key's fields: escaped inside one (and "%", the escape itself)
    return str(text).replace("%", "%25").replace("/", "%2F")


def episode_file_name(key: str, length: int = 180) -> str:
    """A file name for an episode's video or maps: the key made safe, cut to ``length``, plus a digest of it.

    Two keys never give one name (sanitising maps ``/`` and ``_`` alike, and long
    LIBERO-Plus keys share their first characters), so no file overwrites another.

    Examples:
        >>> episode_file_name("libero/s/a/-/0/0") != episode_file_name("libero/s/a_-/0/0")
        True
        >>> episode_file_name("libero/libero_goal/3/-/7/0")
        'libero_libero_goal_3_-_7_0_44269e34'
    """
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", key)[:length]
    return f"{safe}_{hashlib.sha1(key.encode()).hexdigest()[:8]}"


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
        >>> EvalTask("libero_goal", 3, benchmark="liberoplus", name="put_it_light_2", category="light").key
        'liberoplus/libero_goal/put_it_light_2/light/0/0'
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
        """Unique id of the episode: what defines it (benchmark, suite, task, perturbation, init state, seed).

        The task is named by ``name`` when it has one (LIBERO-Plus), else by its
        index in the suite; perturbation specs and other options are part of it.
        Never the episode's position in a task list. A ``/`` or ``%`` inside a
        field is percent-escaped and a category that is literally ``"-"`` (the
        mark of "no category") becomes ``%2D``, so two different episodes never
        share a key (and neither is dropped as a duplicate); ordinary names keep
        the keys they always had.

        Examples:
            >>> EvalTask("s", 0, name="a/b").key, EvalTask("s/a", 0, name="b").key
            ('libero/s/a%2Fb/-/0/0', 'libero/s%2Fa/b/-/0/0')
            >>> EvalTask("s", 0, category="-").key
            'libero/s/0/%2D/0/0'
        """
        task = self.name or str(self.task_id)
        category = "-" if not self.category else "%2D" if self.category == "-" else _field(self.category)
        base = f"{_field(self.benchmark)}/{_field(self.suite)}/{_field(task)}/{category}/{self.episode}/{self.seed}"
        if self.options:
            base += "/" + json.dumps(self.options, sort_keys=True, separators=(",", ":"))
        return base

    def env_key(self) -> tuple:
        """Episodes with the same env key can share one environment instance."""
        return (self.benchmark, self.suite, self.task_id, self.category, json.dumps(self.options, sort_keys=True))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_suites(suites: Sequence[str], known: Iterable[str], benchmark: str) -> None:
    known = list(known)
    for suite in suites:
        if suite not in known:
            raise ValueError(f"unknown {benchmark} suite {suite!r}{did_you_mean(suite, known)} "
                             f"(suites: {', '.join(known)})")


def _episode_ids(episodes: int | Iterable[int], count: int, why: str, indices_below: int | None = None) -> list[int]:
    """``n`` -> ``0..n-1`` (``1 <= n <= count``), or the given indices checked (``>= 0``, ``< indices_below``)."""
    if isinstance(episodes, int):
        if not 1 <= episodes <= count:
            raise ValueError(f"episodes must be in 1..{count} ({why}), got {episodes}")
        return list(range(episodes))
    ids = [int(e) for e in episodes]
    bad = [e for e in ids if e < 0 or (indices_below is not None and e >= indices_below)]
    if bad or not ids:
        rule = "episode indices must be >= 0" if indices_below is None else f"init states must be in 0..{indices_below - 1}"
        raise ValueError(f"{rule}, got {bad or 'none'}")
    return ids


def libero_tasks(
    suites: Sequence[str] = ("libero_spatial", "libero_object", "libero_goal", "libero_10"),
    *,
    task_ids: Iterable[int] | None = None,
    episodes: int | Iterable[int] = 50,
    seed: int = 0,
    options: dict[str, Any] | None = None,
) -> list[EvalTask]:
    """The standard LIBERO protocol: every task x ``episodes`` init states.

    Args:
        suites: LIBERO suites.
        task_ids: task indices (default: all tasks of each suite).
        episodes: a number ``n`` (init states ``0..n-1``, the head of LIBERO's 50)
            or the init-state indices themselves.
        seed: base seed; each episode's seed is :func:`episode_seed` of it.
        options: extra options of every task (see :class:`EvalTask`).

    Raises:
        ValueError: an unknown suite, a task id or an init state out of range.

    Examples:
        >>> tasks = libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=2)
        >>> [(t.task_id, t.episode) for t in tasks]
        [(0, 0), (0, 1), (1, 0), (1, 1)]
        >>> tasks[3].seed == libero_tasks(["libero_spatial", "libero_goal"], task_ids=[1], episodes=2)[3].seed
        True
    """
    suites = list(suites)
    _check_suites(suites, LIBERO_SUITES, "LIBERO")
    episode_ids = _episode_ids(episodes, LIBERO_INIT_STATES, f"LIBERO stores {LIBERO_INIT_STATES} init states per task",
                               indices_below=LIBERO_INIT_STATES)
    out: list[EvalTask] = []
    for suite in suites:
        count = LIBERO_SUITES[suite]
        ids = list(task_ids) if task_ids is not None else list(range(count))
        bad = [t for t in ids if not 0 <= int(t) < count]
        if bad:
            raise ValueError(f"task ids {bad} out of range for {suite} (0..{count - 1})")
        for task_id in ids:
            for episode in episode_ids:
                out.append(EvalTask(suite, int(task_id), episode=int(episode),
                                    seed=episode_seed(seed, suite, int(task_id), int(episode)), options=dict(options or {})))
    return out


def liberoplus_eval_tasks(
    suites: Iterable[str] | None = None,
    categories: Iterable[str] | None = None,
    *,
    runnable_only: bool = False,
    limit: int | None = None,
    seed: int = 0,
    assets: str | os.PathLike | None = None,
    skipped: list | None = None,
) -> list[EvalTask]:
    """The LIBERO-Plus protocol as :class:`EvalTask` episodes (one trial per task).

    Args:
        suites / categories: filters (see :func:`~nowwam.envs.liberoplus.liberoplus_protocol`).
        runnable_only: keep only tasks whose every asset is installed
            (:func:`~nowwam.envs.liberoplus.runnable_tasks`).
        limit: the first ``limit`` tasks after filtering.
        seed: base seed; each task's seed is :func:`episode_seed` of it and its name.
        assets: the LIBERO-Plus asset root to check against.
        skipped: with ``runnable_only``, a list that receives a
            :func:`~nowwam.eval.records.skip_record` for every task left out
            (its missing files named relative to the asset root), so that the
            tables can say per category what did not run and why.
    """
    from nowwam.envs.liberoplus import configure_liberoplus_assets, liberoplus_protocol, runnable_tasks
    from nowwam.eval.records import skip_record

    if limit is not None and limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    tasks = liberoplus_protocol(suites, categories)
    as_eval = lambda t: EvalTask(t.suite, t.index, benchmark="liberoplus", name=t.name,  # noqa: E731
                                 category=t.category, episode=0, seed=episode_seed(seed, t.suite, t.name, 0))
    if runnable_only:
        tasks, missing = runnable_tasks(tasks, assets)
        if skipped is not None and missing:
            root = configure_liberoplus_assets(assets)
            for task in liberoplus_protocol(suites, categories):
                if task.name in missing:
                    files = [_relative(f, root) for f in missing[task.name]]
                    skipped.append(skip_record(as_eval(task), "missing assets", files))
    if limit is not None:
        tasks = tasks[:limit]
    return [as_eval(t) for t in tasks]


def _relative(path: str, root) -> str:
    try:
        return str(os.path.relpath(path, root)) if os.path.isabs(path) and str(path).startswith(str(root)) else str(path)
    except ValueError:
        return str(path)


def robocasa_tasks(
    tasks: Iterable[str] | None = None,
    *,
    episodes: int | Iterable[int] = 50,
    seed: int = 0,
    options: dict[str, Any] | None = None,
) -> list[EvalTask]:
    """The RoboCasa GR1 tabletop protocol: every task x ``episodes`` seeded episodes.

    Episode ``k`` of a task resets the simulator with seed ``seed + k`` (the
    protocol: seeds 0-49, ``seed=0``); the same number seeds the policy.

    Args:
        tasks: protocol task names or ``gr1_unified/...`` ids (default: the 24
            of :data:`~nowwam.envs.robocasa.ROBOCASA_TASKS`).
        episodes: a number ``n`` (episodes ``0..n-1``) or the episode indices.
        seed: offset of the episode seeds.
        options: extra options of every task (see :class:`EvalTask`).

    Examples:
        >>> eps = robocasa_tasks(["PnPCupToDrawerClose"], episodes=2)
        >>> [(t.benchmark, t.name, t.episode, t.seed) for t in eps]
        [('robocasa', 'PnPCupToDrawerClose', 0, 0), ('robocasa', 'PnPCupToDrawerClose', 1, 1)]
        >>> len(robocasa_tasks(episodes=50))
        1200
    """
    from nowwam.envs.robocasa.tasks import EPISODES, ROBOCASA_TASKS, SUITE, resolve_task

    names = list(ROBOCASA_TASKS if tasks is None else tasks)
    for name in names:
        resolve_task(name, strict=not str(name).startswith("gr1_unified/"))
    # any seed is an episode of RoboCasa, so explicit indices may go past the protocol's 50
    episode_ids = _episode_ids(episodes, EPISODES, f"the RoboCasa protocol runs {EPISODES} per task")
    out = []
    for name in names:
        index = ROBOCASA_TASKS.index(name) if name in ROBOCASA_TASKS else -1
        for episode in episode_ids:
            out.append(EvalTask(SUITE, index, benchmark="robocasa", name=str(name), episode=episode,
                                seed=int(seed) + episode, options=dict(options or {})))
    return out


def reused_training_states(tasks: Iterable[EvalTask], train_init_states: Mapping[str, Iterable[int]]) -> dict[str, list[int]]:
    """``{"suite/task_id": [init states]}`` of evaluation episodes that start from a training init state.

    Args:
        tasks: the evaluation episodes.
        train_init_states: ``{"suite/task_id": init states the training data came from}``
            (e.g. :func:`nowwam.demos.generate.demo_init_states` of a scripted dataset).

    Examples:
        >>> tasks = libero_tasks(["libero_object"], task_ids=[0], episodes=3)
        >>> reused_training_states(tasks, {"libero_object/0": [2, 40]})
        {'libero_object/0': [2]}
    """
    used = {str(k): {int(s) for s in v} for k, v in train_init_states.items()}
    out: dict[str, list[int]] = {}
    for task in tasks:
        if task.benchmark != "libero":  # LIBERO-Plus tasks carry their own init states
            continue
        name = f"{task.suite}/{task.task_id}"
        if int(task.episode) in used.get(name, ()):
            out.setdefault(name, []).append(int(task.episode))
    return {k: sorted(set(v)) for k, v in out.items()}


def make_task_env(task: EvalTask, **env_options):
    """Default ``env_fn``: build the env of ``task``.

    ``task.options`` override ``env_options`` (both are forwarded to
    :func:`~nowwam.envs.make_libero_env`,
    :func:`~nowwam.envs.make_liberoplus_env` or
    :func:`~nowwam.envs.robocasa.make_robocasa_env`). ``options["perturbations"]``
    may hold perturbation specs (see :func:`nowwam.envs.perturbations.build_perturbations`).
    """
    kwargs = {**env_options, **task.options}
    if task.benchmark != "liberoplus":
        kwargs.pop("rollout", None)  # how a LIBERO-Plus episode starts; set by the protocol for every benchmark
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
    if task.benchmark == "robocasa":
        from nowwam.envs.robocasa import make_robocasa_env

        # LIBERO-only knobs of shared command lines mean nothing here
        for name in ("render", "perturbations", "sim_hooks", "pixel_transforms"):
            if kwargs.get(name):
                raise ValueError(f"env option {name!r} is not supported by RoboCasa tasks ({task.key})")
            kwargs.pop(name, None)
        return make_robocasa_env(task.name, seed=task.seed, **kwargs)
    raise ValueError(f"unknown benchmark {task.benchmark!r} (task {task.key}); pass your own env_fn")
