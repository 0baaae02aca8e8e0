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
from typing import Any

from tensordict.nn import TensorDictModuleBase

from nowwam.eval.episode import EpisodeRunner, chunked
from nowwam.eval.identity import run_id, weights_digest
from nowwam.eval.records import EpisodeLog
from nowwam.eval.setup import SetupMismatchError, changed_episodes, run_setup
from nowwam.eval.shard import parse_shard, protocol_digest, shard_results_path, shard_tasks, write_shard_manifest
from nowwam.eval.tasks import EvalTask, make_task_env, reused_training_states
from nowwam.eval.workers import WorkerPool, WorkerStartupError
from nowwam.folder_lock import FolderLock, lock_path_beside
from nowwam.progress_bar import progress_bar

__all__ = ["EpisodeRunner", "WorkerStartupError", "chunked", "evaluate", "video_keys"]

log = logging.getLogger(__name__)


#: benchmarks whose simulator takes the LIBERO gripper command (exactly -1 open / +1 close)
_LIBERO_GRIPPER_BENCHMARKS = ("libero", "liberoplus")


def _check_gripper_convention(policy: Any, tasks: Sequence[EvalTask]) -> None:
    """Refuse a policy folder's policy that records no gripper convention on a LIBERO benchmark.

    A policy trained on data whose gripper fits neither convention (``gripper="auto"`` on, e.g., an
    SO-101 set in degrees) would send unmapped values to the simulator's gripper. Policies that do not
    come from a policy folder (no ``recipe``) are the caller's business and pass.
    """
    recipe = getattr(policy, "recipe", None)
    if not isinstance(recipe, Mapping) or "data.gripper" not in recipe or recipe["data.gripper"] is not None:
        return
    benchmarks = sorted({t.benchmark for t in tasks if t.benchmark in _LIBERO_GRIPPER_BENCHMARKS})
    if benchmarks:
        raise ValueError(
            f"evaluate: the policy records no gripper convention (policy.json 'gripper': null; its training data's "
            f"gripper fit neither 'pm1' nor 'unit'), so its gripper dim cannot be mapped to the {'/'.join(benchmarks)} "
            "simulator's -1 / +1; train on data with a LIBERO gripper, or declare it (--gripper pm1 | unit).")


def _check_run_args(num_workers, chunk_size, execute, episode_timeout) -> None:
    if not isinstance(num_workers, int) or num_workers < 0:
        raise ValueError(f"num_workers must be an int >= 0 (0: run in this process), got {num_workers!r}")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be an int >= 1 or None, got {chunk_size!r}")
    if chunk_size is not None and execute is not None and not 1 <= execute <= chunk_size:
        raise ValueError(f"execute must be in 1..chunk_size={chunk_size}, got {execute!r}")
    if episode_timeout is not None and not episode_timeout > 0:
        raise ValueError(f"episode_timeout must be > 0 seconds, got {episode_timeout!r}")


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
    video_dir: str | os.PathLike | None = None,
    videos_per_task: int | None = None,
    retry_errors: bool = False,
    episode_timeout: float | None = None,
    verbose: bool = False,
    render_every_step: bool = False,
    progress: bool = True,
    setup: Mapping[str, Any] | None = None,
    rerun_changed: bool = False,
    shard: str | tuple[int, int] | None = None,
    train_init_states: Mapping[str, Iterable[int]] | None = None,
    policy_digest: str | None = None,
) -> list[dict[str, Any]]:
    """Evaluate a policy on ``tasks``, appending one record per episode to ``results``.

    Episodes already in ``results`` are skipped (``retry_errors=True`` re-runs
    the ones that failed with an error). Each record stores the run's setup
    (``env_options``, ``chunk_size``, ``execute`` and ``setup``); if recorded
    episodes of ``tasks`` were run with another setup, the call refuses with
    :class:`~nowwam.eval.setup.SetupMismatchError` naming what changed, or
    re-runs them with ``rerun_changed=True`` (the new records supersede the old).

    Args:
        tasks: the episodes.
        results: the ``.jsonl`` log (with ``shard``: the name the shards derive theirs from).
        policy: the policy, for ``num_workers=0`` (in-process).
        policy_fn: a picklable zero-argument factory of the policy; required
            for ``num_workers > 0`` (each worker builds its own).
        env_fn: picklable ``env_fn(task, **env_options)``.
        env_options: extra env kwargs (e.g. ``{"image_size": 224, "max_steps": "long"}``).
        num_workers: worker processes (0: run here).
        chunk_size / execute: chunk execution (16 / 12 for NowWAM).
        video_dir: save one video per episode (a failed write is a warning on the record).
        videos_per_task: with ``video_dir``, only the first ``n`` episodes (by
            init state) of each task and perturbation get a video (``None``:
            all); the others render only what the policy reads.
        retry_errors: re-run episodes recorded with an error.
        episode_timeout: seconds after which a worker's episode is killed and
            recorded as an error (workers only).
        verbose: log one INFO line per episode (shown above the progress bar when the
            caller configured no logging).
        render_every_step: render the cameras at every step, not only at the
            replanning steps the policy reads (results are the same; slower).
        progress: show a progress bar (count, ETA, successes / failures / errors).
        setup: anything else the results depend on (policy name, checkpoint...);
            stored in the records and compared on resume.
        rerun_changed: re-run recorded episodes whose setup differs instead of refusing.
        shard: ``"K/N"`` or ``(K, N)``: run only the K-th of N blocks of ``tasks``
            into ``<results stem>.shard-K-of-N.jsonl`` (merge with
            :func:`~nowwam.eval.shard.merge_shards`).
        train_init_states: ``{"suite/task_id": init states used for training}``;
            a ``UserWarning`` lists evaluation episodes that reuse one.
        policy_digest: :func:`~nowwam.eval.identity.weights_digest` of the policy, stored in
            every record's setup and in shard manifests; each worker's own copy is checked
            against it. Default: computed from ``policy``, or from one ``policy_fn()`` built
            here when running workers (pass it to skip that build).

    Returns:
        The records of ``tasks`` (of this shard, with ``shard``), old and new, in task order.

    Raises:
        SetupMismatchError: see above.
        WorkerStartupError: a worker could not start (the cause is in the message).
        FolderBusyError: another live process evaluates into ``results`` (its pid is in the message);
            the run holds ``.<results name>.lock`` beside it until it returns.
        UnsafePathError: ``results`` is a symlink (a folder someone sent you).
    """
    if (policy is None) == (policy_fn is None):
        raise ValueError("pass exactly one of policy= (in-process) or policy_fn= (picklable factory)")
    if num_workers and policy_fn is None:
        raise ValueError("num_workers > 0 needs policy_fn=, a picklable factory building the policy in each worker")
    _check_run_args(num_workers, chunk_size, execute, episode_timeout)
    unique: dict[str, EvalTask] = {}
    for task in tasks:
        unique.setdefault(task.key, task)
    tasks = list(unique.values())
    log_path = results if shard is None else shard_results_path(results, *parse_shard(shard))
    # one evaluation at a time on a results file (a shard's own file, so shards may run side by side):
    # a second process is refused naming the holder; the lock of a killed run is taken over. Workers are
    # spawned (they inherit no descriptor) and write nothing, so they never need it.
    with FolderLock(lock_path_beside(log_path), f"results file {log_path}").acquire(wait=False):
        protocol_keys = [t.key for t in tasks]
        if shard is not None:
            tasks = shard_tasks(tasks, *parse_shard(shard))
        if train_init_states:
            _warn_reused(tasks, train_init_states)
        filmed = None if video_dir is None or videos_per_task is None else video_keys(tasks, videos_per_task)
        runner_kwargs = dict(env_fn=env_fn, env_options=env_options, chunk_size=chunk_size, execute=execute,
                             video_dir=video_dir, render_every_step=render_every_step, video_keys=filmed)
        pool = None
        try:
            # the weights that run are part of the run's identity: built once, here or in each worker
            if num_workers == 0:
                policy = policy if policy is not None else policy_fn()
                _check_gripper_convention(policy, tasks)
                policy_digest = weights_digest(policy) if policy_digest is None else policy_digest
            else:
                pool = WorkerPool(policy_fn, runner_kwargs, min(num_workers, max(len(tasks), 1)))
                policy_digest = pool.wait_ready() if policy_digest is None else policy_digest
            this_setup = run_setup(env_options, chunk_size=chunk_size, execute=execute,
                                   extra={**(setup or {}), "policy_digest": policy_digest})
            this_run = run_id(protocol_digest(protocol_keys), this_setup)  # the whole list: every shard agrees
            log = EpisodeLog(log_path)
            recorded = log.records()
            changed = changed_episodes(recorded, [t.key for t in tasks], this_setup)
            if changed and not rerun_changed:
                example = next(iter(changed.values()))
                raise SetupMismatchError(
                    f"{log_path} holds {len(changed)} of these episodes run with another setup ({'; '.join(example)}). "
                    "Use another results file, or re-run them with rerun_changed=True (CLI: --rerun-changed); "
                    "the new records then supersede the old ones in tables."
                )
            if shard is not None:  # after the setup check: a refused resume leaves the manifest as it was
                write_shard_manifest(results, protocol_keys, *parse_shard(shard), policy_digest=policy_digest,
                                     run_id=this_run)
            done = {r["key"] for r in recorded
                    if (not retry_errors or r.get("error") is None) and r["key"] not in changed}
            todo = [task for task in tasks if task.key not in done]
            bar = _Progress(len(todo), len(tasks) - len(todo), progress, verbose)

            def report(record):
                record["setup"], record["run_id"] = this_setup, this_run
                log.append(record)
                bar.update(record)

            try:
                if pool is None:
                    runner = EpisodeRunner(policy, **runner_kwargs)
                    try:
                        for task in todo:
                            report(runner.run(task))
                    finally:
                        runner.close()
                else:
                    pool.run(todo, episode_timeout, report, expected_digest=policy_digest)
            finally:
                bar.close()
        finally:
            if pool is not None:
                pool.close()
        by_key = {r["key"]: r for r in log.records()}
        return [by_key[t.key] for t in tasks if t.key in by_key]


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
