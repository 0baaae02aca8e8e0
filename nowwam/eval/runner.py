"""Run a TorchRL policy over a list of :class:`~nowwam.eval.EvalTask` episodes.

* chunked execution: the policy returns an action chunk
  (``("vla_action", "chunk")``, ``[*B, chunk, action_dim]``) and
  :class:`~torchrl.modules.MultiStepActorWrapper` executes ``execute`` of its
  ``chunk_size`` actions before re-planning (NowWAM: 12 of 16);
* one JSON line per finished episode in an :class:`~nowwam.eval.EpisodeLog`,
  so a killed run resumes where it stopped;
* an exception while building or stepping an env becomes an ``error`` record
  and the run goes on; with worker processes, a worker that dies (segfault,
  OOM kill, timeout) during an episode is recorded the same way and replaced,
  while a worker that cannot *start* (its policy factory or an import fails)
  stops the run with :class:`WorkerStartupError` naming the cause, before any
  episode is burnt;
* optional per-episode videos: a video that cannot be written is a warning on
  the record (``video_error``), never an error of the episode;
* every record stores the run's setup (env options, chunking,
  :func:`~nowwam.eval.setup.run_setup`); resuming with another setup refuses
  (:class:`~nowwam.eval.setup.SetupMismatchError`) unless asked to re-run;
* a progress bar with the episode count, successes, errors and ETA;
* ``shard=(K, N)`` runs the K-th block of the task list (:mod:`nowwam.eval.shard`).
* one evaluation at a time per results file: the run holds an exclusive
  :class:`~nowwam.folder_lock.FolderLock` beside it, so a second process is
  refused by name instead of mixing its records in.
* render only what is read: the LIBERO / LIBERO-Plus envs render their
  cameras only at the replanning steps (every ``execute`` steps), unless a
  video is recorded or ``render_every_step=True`` (see
  :mod:`nowwam.envs.frame_gate`); every policy call checks that the frame it
  reads was rendered.
"""

import json
import logging
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from tensordict.nn import TensorDictModuleBase

from nowwam.eval.episode import EpisodeRunner, chunked
from nowwam.eval.identity import run_id, weights_digest
from nowwam.eval.policy_checks import PolicyCheck
from nowwam.eval.records import EpisodeLog
from nowwam.eval.setup import SetupMismatchError, changed_episodes, run_setup
from nowwam.eval.shard import parse_shard, protocol_digest, shard_results_path, shard_tasks, write_shard_manifest
from nowwam.eval.tasks import EvalTask, make_task_env, reused_training_states
from nowwam.eval.workers import WorkerPool, WorkerStartupError
from nowwam.folder_lock import FolderLock, lock_path_beside
from nowwam.progress_bar import progress_bar

__all__ = ["EpisodeRunner", "RunOptions", "WorkerStartupError", "check_chunking", "chunked", "evaluate", "video_keys"]

log = logging.getLogger(__name__)




def check_chunking(chunk_size: int | None, execute: int | None,
                   names: tuple[str, str] = ("chunk_size", "execute")) -> None:
    """The one check of chunked execution: ``1 <= execute <= chunk_size`` (``names``: how the caller spells them).

    Examples:
        >>> check_chunking(16, 12)
        >>> check_chunking(8, 12, names=("--chunk-size", "--execute"))
        Traceback (most recent call last):
        ...
        ValueError: --execute 12 must be in 1..--chunk-size 8
    """
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"{names[0]} must be an int >= 1 or None, got {chunk_size!r}")
    if chunk_size is not None and execute is not None and not 1 <= execute <= chunk_size:
        raise ValueError(f"{names[1]} {execute!r} must be in 1..{names[0]} {chunk_size}")


def _check_run_args(policy, policy_fn, num_workers, chunk_size, execute, episode_timeout) -> None:
    if (policy is None) == (policy_fn is None):
        raise ValueError("pass exactly one of policy= (in-process) or policy_fn= (picklable factory)")
    if num_workers and policy_fn is None:
        raise ValueError("num_workers > 0 needs policy_fn=, a picklable factory building the policy in each worker")
    if not isinstance(num_workers, int) or num_workers < 0:
        raise ValueError(f"num_workers must be an int >= 0 (0: run in this process), got {num_workers!r}")
    check_chunking(chunk_size, execute)
    if episode_timeout is not None and not episode_timeout > 0:
        raise ValueError(f"episode_timeout must be > 0 seconds, got {episode_timeout!r}")


@dataclass(frozen=True)
class RunOptions:
    """How an evaluation runs, beside what it evaluates (the keywords of :func:`evaluate` after ``setup``).

    Args:
        video_dir: save one video per episode (a failed write is a warning on the record).
        videos_per_task: with ``video_dir``, only the first ``n`` episodes (by init state) of each task and
            perturbation get a video (``None``: all); the others render only what the policy reads.
        retry_errors: re-run episodes recorded with an error.
        episode_timeout: seconds after which a worker's episode is killed and recorded as an error (workers only).
        verbose: log one INFO line per episode (shown above the progress bar when the caller configured no logging).
        render_every_step: render the cameras at every step, not only at the replanning steps the policy reads
            (results are the same; slower).
        progress: show a progress bar (count, ETA, successes / failures / errors).
        rerun_changed: re-run recorded episodes whose setup differs instead of refusing.
        shard: ``"K/N"`` or ``(K, N)``: run only the K-th of N blocks of the tasks into
            ``<results stem>.shard-K-of-N.jsonl`` (merge with :func:`~nowwam.eval.shard.merge_shards`).
        train_init_states: ``{"suite/task_id": init states used for training}``; a ``UserWarning`` lists
            evaluation episodes that reuse one.
    """

    video_dir: str | os.PathLike | None = None
    videos_per_task: int | None = None
    retry_errors: bool = False
    episode_timeout: float | None = None
    verbose: bool = False
    render_every_step: bool = False
    progress: bool = True
    rerun_changed: bool = False
    shard: str | tuple[int, int] | None = None
    train_init_states: Mapping[str, Iterable[int]] | None = None


def _run_options(options: RunOptions | None, keywords: Mapping[str, Any]) -> RunOptions:
    names = {f.name for f in fields(RunOptions)}
    unknown = sorted(set(keywords) - names)
    if unknown:
        raise TypeError(f"evaluate() got unexpected keyword argument(s) {unknown}; run options are {sorted(names)}")
    if options is not None and keywords:
        raise TypeError(f"evaluate(): pass run options as options=RunOptions(...) or as keywords, not both "
                        f"({sorted(keywords)})")
    return options if options is not None else RunOptions(**keywords)


class _EpisodeLines(logging.Handler):
    """``verbose=True`` for a caller that configured no logging: the episode lines above the bar (tqdm.write)."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm.auto import tqdm

        tqdm.write(self.format(record), file=sys.stdout)


class _Progress:
    """tqdm bar over the episodes to run: count, ETA, successes and errors so far.

    With ``verbose``, one INFO line per episode on this module's logger; when
    nothing handles that logger, they are shown above the bar for the run.
    """

    def __init__(self, total: int, done: int, enabled: bool, verbose: bool):
        # a bar on a terminal; in a log file a plain line every 30 s or 10 % of the episodes
        self.bar = progress_bar(total=total + done, initial=done, desc="eval", unit="episode", dynamic_ncols=True,
                                disable=not enabled, mininterval=0.1)
        self.verbose, self.counts = verbose, {"ok": 0, "fail": 0, "error": 0}
        self._handler, self._level = None, log.level
        if verbose and not log.hasHandlers():
            self._handler = _EpisodeLines()
            log.addHandler(self._handler)
            log.setLevel(logging.INFO)

    def update(self, record: dict[str, Any]) -> None:
        status = "error" if record["error"] else ("ok" if record["success"] else "fail")
        self.counts[status] += 1
        if self.verbose:
            note = " (video not written)" if record.get("video_error") else ""
            log.info("%s %s steps=%s t=%ss%s", status.upper() if status == "error" else status, record["key"],
                     record["steps"], record["time_s"], note)
        self.bar.update(1)
        self.bar.set_postfix(self.counts, refresh=False)

    def close(self) -> None:
        self.bar.close()
        if self._handler is not None:
            log.removeHandler(self._handler)
            log.setLevel(self._level)
            self._handler = None


def evaluate(
    tasks: Sequence[EvalTask],
    results: str | os.PathLike,
    *,
    policy: TensorDictModuleBase | None = None,
    policy_fn: Callable[[], TensorDictModuleBase] | None = None,
    env_fn: Callable[..., Any] = make_task_env,
    env_options: dict[str, Any] | None = None,
    num_workers: int = 0,
    chunk_size: int | None = 16,
    execute: int | None = 12,
    setup: Mapping[str, Any] | None = None,
    policy_digest: str | None = None,
    options: RunOptions | None = None,
    **run_options: Any,
) -> list[dict[str, Any]]:
    """Evaluate a policy on ``tasks``, appending one record per episode to ``results`` (a killed run resumes).

    Each record stores the run's setup (``env_options``, ``chunk_size``, ``execute``, ``setup`` and the
    policy's weights digest); recorded episodes run with another setup are refused
    (:class:`~nowwam.eval.setup.SetupMismatchError`, naming what changed) or re-run with ``rerun_changed``.

    Args:
        tasks: the episodes (duplicates by key run once).
        results: the ``.jsonl`` log (with ``shard``: the name the shards derive theirs from).
        policy / policy_fn: the policy (in-process), or a picklable zero-argument factory of it
            (required for ``num_workers > 0``: each worker builds its own); exactly one.
        env_fn / env_options: picklable ``env_fn(task, **env_options)``; e.g. ``{"image_size": 224,
            "max_steps": "long"}`` (:meth:`nowwam.eval.benchmarks.Benchmark.env_options` builds them).
        num_workers: worker processes (0: run here).
        chunk_size / execute: chunk execution (16 / 12 for NowWAM).
        setup: anything else the results depend on (policy name, checkpoint...), compared on resume.
        policy_digest: :func:`~nowwam.eval.identity.weights_digest` of the policy (default: computed here,
            or reported by the workers, each checked against it).
        options / **run_options: a :class:`RunOptions`, or its fields as keywords (``video_dir=``,
            ``progress=``, ``shard=``, ...).

    Returns:
        The records of ``tasks`` (of this shard, with ``shard``), old and new, in task order.

    Raises:
        ValueError: bad arguments; a policy reading another image size than the envs are built at; a
            policy folder's policy without a gripper convention on LIBERO.
        SetupMismatchError: see above. WorkerStartupError: a worker could not start (the cause is named).
        FolderBusyError: another process evaluates into ``results``. UnsafePathError: ``results`` is a link.
    """
    run = _run_options(options, run_options)
    _check_run_args(policy, policy_fn, num_workers, chunk_size, execute, run.episode_timeout)
    tasks = _unique(tasks)
    shard = None if run.shard is None else parse_shard(run.shard)
    log_path = results if shard is None else shard_results_path(results, *shard)
    # one evaluation at a time on a results file (a shard's own file, so shards may run side by side):
    # a second process is refused naming the holder; workers are spawned and write nothing, so never need it
    with FolderLock(lock_path_beside(log_path), f"results file {log_path}").acquire(wait=False):
        protocol_keys = [t.key for t in tasks]
        tasks = tasks if shard is None else shard_tasks(tasks, *shard)
        if run.train_init_states:
            _warn_reused(tasks, run.train_init_states)
        filmed = None if run.video_dir is None or run.videos_per_task is None else video_keys(tasks, run.videos_per_task)
        runner_kwargs = dict(env_fn=env_fn, env_options=env_options, chunk_size=chunk_size, execute=execute,
                             video_dir=run.video_dir, render_every_step=run.render_every_step, video_keys=filmed)
        pool = None
        try:  # the weights that run are part of the run's identity: built once, here or in each worker
            policy, pool, policy_digest = _start_policy(policy, policy_fn, num_workers, tasks, runner_kwargs,
                                                        policy_digest)
            this_setup = run_setup(env_options, chunk_size=chunk_size, execute=execute,
                                   extra={**(setup or {}), "policy_digest": policy_digest})
            this_run = run_id(protocol_digest(protocol_keys), this_setup)  # the whole list: every shard agrees
            log = EpisodeLog(log_path)
            todo = _episodes_to_run(log, log_path, tasks, this_setup, run)
            if shard is not None:  # after the setup check: a refused resume leaves the manifest as it was
                write_shard_manifest(results, protocol_keys, *shard, policy_digest=policy_digest, run_id=this_run)
            bar = _Progress(len(todo), len(tasks) - len(todo), run.progress, run.verbose)
            _run_episodes(todo, _Report(log, bar, this_setup, this_run), policy, pool, runner_kwargs, run, policy_digest)
        finally:
            if pool is not None:
                pool.close()
        by_key = {r["key"]: r for r in log.records()}
        return [by_key[t.key] for t in tasks if t.key in by_key]


def _start_policy(policy, policy_fn, num_workers: int, tasks: Sequence[EvalTask], runner_kwargs: dict[str, Any],
                  policy_digest: str | None):
    """``(policy, pool, digest)``: the policy built and checked here, or a started worker pool reporting its digest."""
    check = PolicyCheck.of(tasks, runner_kwargs["env_fn"], runner_kwargs["env_options"])
    if num_workers == 0:
        policy = policy if policy is not None else policy_fn()
        check(policy)
        return policy, None, weights_digest(policy) if policy_digest is None else policy_digest
    # each worker runs the same check right after building its policy (a refusal comes back as ValueError)
    pool = WorkerPool(policy_fn, runner_kwargs, min(num_workers, max(len(tasks), 1)), policy_check=check)
    try:
        digest = pool.wait_ready(policy_digest)
    except BaseException:
        pool.close()  # no worker outlives a refused or failed start
        raise
    return policy, pool, digest


def _episodes_to_run(log: EpisodeLog, log_path, tasks: Sequence[EvalTask], this_setup: dict[str, Any],
                     run: RunOptions) -> list[EvalTask]:
    """The tasks not yet recorded under this setup; a recorded episode of another setup is refused or re-run."""
    recorded = log.records()
    changed = changed_episodes(recorded, [t.key for t in tasks], this_setup)
    if changed and not run.rerun_changed:
        example = next(iter(changed.values()))
        raise SetupMismatchError(
            f"{log_path} holds {len(changed)} of these episodes run with another setup ({'; '.join(example)}). "
            "Use another results file, or re-run them with rerun_changed=True (CLI: --rerun-changed); "
            "the new records then supersede the old ones in tables."
        )
    done = {r["key"] for r in recorded if (not run.retry_errors or r.get("error") is None) and r["key"] not in changed}
    return [task for task in tasks if task.key not in done]


def _unique(tasks: Iterable[EvalTask]) -> list[EvalTask]:
    """The tasks with duplicate keys dropped (the first kept, in order)."""
    unique: dict[str, EvalTask] = {}
    for task in tasks:
        unique.setdefault(task.key, task)
    return list(unique.values())


class _Report:
    """Stamps each finished record with the run's setup and id, appends it to the log, advances the bar."""

    def __init__(self, log: EpisodeLog, bar: _Progress, setup: dict[str, Any], run_id: str):
        self.log, self.bar, self.setup, self.run_id = log, bar, setup, run_id

    def __call__(self, record: dict[str, Any]) -> None:
        record["setup"], record["run_id"] = self.setup, self.run_id
        self.log.append(record)
        self.bar.update(record)


def _run_episodes(todo, report: _Report, policy, pool, runner_kwargs, run: RunOptions, policy_digest) -> None:
    """Run ``todo`` here (one :class:`EpisodeRunner`) or on the worker pool, reporting each record."""
    try:
        if pool is not None:
            pool.run(todo, run.episode_timeout, report, expected_digest=policy_digest)
            return
        runner = EpisodeRunner(policy, **runner_kwargs)
        try:
            for task in todo:
                report(runner.run(task))
        finally:
            runner.close()
    finally:
        report.bar.close()


def _warn_reused(tasks: Sequence[EvalTask], train_init_states: Mapping[str, Iterable[int]]) -> None:
    reused = reused_training_states(tasks, train_init_states)
    if reused:
        shown = ", ".join(f"{name}: {states}" for name, states in sorted(reused.items()))
        warnings.warn(f"{sum(map(len, reused.values()))} evaluation episode(s) start from init states the policy "
                      f"was trained on ({shown}); their success measures recall, not generalisation",
                      UserWarning, stacklevel=3)


def video_keys(tasks: Iterable[EvalTask], per_task: int) -> set[str]:
    """Keys of the first ``per_task`` episodes (lowest init state, then seed) of each task and perturbation.

    Defined by the episodes themselves, not by list order or shard, so a
    resumed or sharded run films the same episodes.

    Examples:
        >>> from nowwam.eval.tasks import libero_tasks
        >>> keys = video_keys(libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=3), 1)
        >>> sorted(k.split("/")[2:4] for k in keys)
        [['0', '-'], ['1', '-']]
    """
    if isinstance(per_task, bool) or not isinstance(per_task, int) or per_task < 0:
        raise ValueError(f"videos_per_task must be an int >= 0, got {per_task!r}")
    groups: dict[tuple, list[EvalTask]] = {}
    for task in tasks:
        name = task.name or str(task.task_id)
        groups.setdefault((task.benchmark, task.suite, name, task.category, json.dumps(task.options, sort_keys=True, default=str)),
                          []).append(task)
    return {t.key for group in groups.values() for t in sorted(group, key=lambda t: (t.episode, t.seed, t.key))[:per_task]}
