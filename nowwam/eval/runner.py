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
* render only what is read: the LIBERO / LIBERO-Plus envs render their
  cameras only at the replanning steps (every ``execute`` steps), unless a
  video is recorded or ``render_every_step=True`` (see
  :mod:`nowwam.envs.frame_gate`); every policy call checks that the frame it
  reads was rendered.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import re
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import BatchSizeTransform, InitTracker, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from nowwam.eval.records import EpisodeLog
from nowwam.eval.setup import SetupMismatchError, changed_episodes, run_setup
from nowwam.eval.shard import parse_shard, shard_results_path, shard_tasks, write_shard_manifest
from nowwam.eval.tasks import EvalTask, make_task_env, reused_training_states
from nowwam.keys import IMAGE_KEY, INSTRUCTION_KEY, WRIST_IMAGE_KEY

__all__ = ["EpisodeRunner", "WorkerStartupError", "chunked", "evaluate", "video_keys"]


class WorkerStartupError(RuntimeError):
    """A worker process failed before running any episode (policy factory, import, env setup)."""


def chunked(policy: TensorDictModuleBase, chunk_size: int | None = 16, execute: int | None = 12) -> TensorDictModuleBase:
    """Wrap a chunk-emitting policy in :class:`~torchrl.modules.MultiStepActorWrapper`.

    ``chunk_size=None`` returns ``policy`` unchanged (it emits one action per call).
    """
    if chunk_size is None or isinstance(policy, MultiStepActorWrapper):
        return policy
    return MultiStepActorWrapper(policy, n_steps=chunk_size, replan_interval=execute)


class _CheckFrameRendered(TensorDictModuleBase):
    """Refuse to run the policy on an observation whose frames were not rendered.

    Guards render-only-when-read: the env's schedule and the chunk wrapper's
    replanning must agree, or the policy would silently see black frames.
    """

    def __init__(self, policy: TensorDictModuleBase):
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.gate = None  # the current env's FrameGate (None: always rendered)

    def forward(self, tensordict):
        if self.gate is not None and not self.gate.last_rendered:
            raise RuntimeError(
                f"the policy read the observation of a step whose frames were not rendered (gate at sim step "
                f"{self.gate.steps}, read_every={self.gate.read_every}); render-only-when-read is out of sync "
                "with the chunk wrapper: pass render_every_step=True"
            )
        return self.policy(tensordict)


def _add_batch_dim(data):
    return data.reshape(1)


class _FitAction(TensorDictModuleBase):
    """Reshape the dispatched action to the env's action shape.

    On a batch-less env :class:`~torchrl.modules.MultiStepActorWrapper` hands
    the policy a batch of one and dispatches ``[1, action_dim]``; LIBERO wants
    ``[action_dim]``.
    """

    def __init__(self, policy: TensorDictModuleBase, shape: tuple[int, ...], action_key="action"):
        super().__init__()
        self.policy, self.shape, self.action_key = policy, shape, action_key
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict):
        tensordict = self.policy(tensordict)
        action = tensordict.get(self.action_key)
        if action.numel() != torch.Size(self.shape).numel():
            raise RuntimeError(
                f"policy produced {self.action_key!r} of shape {tuple(action.shape)}; the env expects {self.shape}"
            )
        tensordict.set(self.action_key, action.reshape(self.shape))
        return tensordict


def _error_text(err: BaseException) -> str:
    tb = traceback.format_exception(type(err), err, err.__traceback__)
    return f"{type(err).__name__}: {err}\n" + "".join(tb[-3:])


class EpisodeRunner:
    """Runs episodes in the current process, reusing an env across episodes of one task.

    Args:
        policy: a TensorDict policy (already chunked or not, see ``chunk_size``).
        env_fn: ``env_fn(task, **env_options) -> EnvBase``.
        env_options: extra kwargs of ``env_fn``.
        chunk_size / execute: chunk execution (``chunk_size=None``: policy
            returns single actions).
        video_dir: if set, write ``<video_dir>/<key>.mp4`` (or ``.gif``).
        video_keys: with ``video_dir``, record only the episodes with these
            keys (``None``: every episode). Episodes without a video keep
            render-only-when-read, so a few videos do not slow the whole run.
        max_steps: rollout cap when the env has no ``max_episode_steps``.
        render_every_step: render the cameras at every step even when no
            video is recorded (default: only at the steps the policy reads).
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        env_fn: Callable[..., Any] = make_task_env,
        env_options: dict[str, Any] | None = None,
        *,
        chunk_size: int | None = 16,
        execute: int | None = 12,
        video_dir: str | os.PathLike | None = None,
        video_keys: Iterable[str] | None = None,
        max_steps: int = 1000,
        render_every_step: bool = False,
    ):
        self._read_every = None
        self._frame_check = None
        if chunk_size is not None and not isinstance(policy, MultiStepActorWrapper) and not render_every_step:
            self._frame_check = policy = _CheckFrameRendered(policy)
            self._read_every = execute if execute is not None else chunk_size
        self.policy = chunked(policy, chunk_size, execute)
        self.env_fn = env_fn
        self.env_options = dict(env_options or {})
        self.video_dir = None if video_dir is None else Path(video_dir)
        self.video_keys = None if video_keys is None else frozenset(video_keys)
        self.max_steps = max_steps
        self._env = None
        self._env_key = None

    def _get_env(self, task: EvalTask):
        if self._env is not None and self._env_key == task.env_key():
            base = self._env.base_env
            if hasattr(base, "init_state_id"):
                base.init_state_id = int(task.episode)
                return self._env
            if getattr(base, "reusable_across_episodes", False):  # episodes differ by their seed only
                return self._env
        self.close()
        env = self.env_fn(task, **self.env_options)
        if not isinstance(env, TransformedEnv):
            env = TransformedEnv(env)
        if env.batch_size == torch.Size([]):
            # MultiStepActorWrapper caches chunks with a batch dim: give the env one
            env.append_transform(BatchSizeTransform(reshape_fn=_add_batch_dim))
        env.append_transform(InitTracker())
        self._env, self._env_key = env, task.env_key()
        return env

    def _wants_video(self, task: EvalTask) -> bool:
        return self.video_dir is not None and (self.video_keys is None or task.key in self.video_keys)

    def _schedule_frames(self, env, every_step: bool) -> None:
        # per episode: an episode with a video needs every frame, the others only the frames the policy reads
        from nowwam.envs.frame_gate import schedule_frame_reads

        if self._frame_check is None:
            return
        on_read = schedule_frame_reads(env, None if every_step else self._read_every)
        self._frame_check.gate = env.base_env.sim_env.frames if on_read else None

    def close(self) -> None:
        if self._env is not None:
            try:
                self._env.close()
            except Exception:  # noqa: BLE001 - a broken env must not stop the run
                pass
        self._env = self._env_key = None
        if self._frame_check is not None:
            self._frame_check.gate = None

    def run(self, task: EvalTask) -> dict[str, Any]:
        start = time.perf_counter()
        record: dict[str, Any] = {
            "key": task.key,
            "benchmark": task.benchmark,
            "suite": task.suite,
            "task": task.name or str(task.task_id),
            "task_id": task.task_id,
            "category": task.category,
            "episode": task.episode,
            "seed": task.seed,
            "success": False,
            "steps": 0,
            "time_s": 0.0,
            "error": None,
            "instruction": None,
        }
        try:
            env = self._get_env(task)
            video = self._wants_video(task)
            self._schedule_frames(env, every_step=video)
            env.set_seed(task.seed)
            torch.manual_seed(task.seed)
            limit = getattr(env.base_env, "max_episode_steps", None) or self.max_steps
            policy = _FitAction(self.policy, tuple(env.action_spec.shape))
            with torch.no_grad():
                rollout = env.rollout(limit, policy, break_when_any_done=True)
            # what the env says about itself (e.g. RoboCasa: stand_in_assets) goes into the record
            record.update(getattr(env.base_env, "episode_record_fields", dict)())
            record["steps"] = int(rollout.shape[-1])
            record["success"] = bool(rollout["next", "success"].any()) if ("next", "success") in rollout.keys(True) else False
            if INSTRUCTION_KEY in rollout.keys():
                instruction = rollout.reshape(-1)[0].get(INSTRUCTION_KEY)
                instruction = getattr(instruction, "data", instruction)  # NonTensorData -> str
                record["instruction"] = instruction if isinstance(instruction, str) else str(instruction)
        except Exception as err:  # noqa: BLE001 - isolate the failing env, keep the run going
            record["error"] = _error_text(err)
            self.close()
        else:
            if video:
                self._record_video(task, rollout, record)
        record["time_s"] = round(time.perf_counter() - start, 3)
        return record

    def _record_video(self, task: EvalTask, rollout, record: dict[str, Any]) -> None:
        # the outcome is already decided: a video that cannot be written (read-only or full disk,
        # no frames) is a warning on the record, never an error of the episode
        try:
            record["video"] = str(self._save_video(task, rollout))
        except Exception as err:  # noqa: BLE001
            record["video_error"] = f"{type(err).__name__}: {err}"
            warnings.warn(f"episode {task.key}: video not written ({record['video_error']})", RuntimeWarning, stacklevel=2)

    def _save_video(self, task: EvalTask, rollout) -> Path:
        from nowwam.eval.video import save_video

        keys = rollout["next"].keys(True)
        frames = rollout["next", *IMAGE_KEY]
        if WRIST_IMAGE_KEY in keys:
            frames = torch.cat([frames, rollout["next", *WRIST_IMAGE_KEY]], -1)
        # readable and unique: long LIBERO-Plus keys are cut, the digest keeps them apart
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", task.key)[:180] + "_" + hashlib.sha1(task.key.encode()).hexdigest()[:8]
        return save_video(frames.reshape(-1, *frames.shape[-3:]), self.video_dir / f"{name}.mp4")


def _worker(conn, policy_fn, runner_kwargs) -> None:
    # each worker owns one MuJoCo/EGL context and one policy instance
    torch.set_num_threads(1)
    try:
        runner = EpisodeRunner(policy_fn(), **runner_kwargs)
    except BaseException as err:  # noqa: BLE001 - reported to the parent, which stops the run
        conn.send(("startup_error", "".join(traceback.format_exception(type(err), err, err.__traceback__))))
        conn.close()
        return
    conn.send(("ready", None))
    while True:
        message = conn.recv()
        if message is None:
            break
        conn.send(("start", None))  # the episode clock starts now, not at spawn/import time
        conn.send(("done", runner.run(EvalTask(**message))))
    runner.close()


def _check_run_args(num_workers, chunk_size, execute, episode_timeout) -> None:
    if not isinstance(num_workers, int) or num_workers < 0:
        raise ValueError(f"num_workers must be an int >= 0 (0: run in this process), got {num_workers!r}")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be an int >= 1 or None, got {chunk_size!r}")
    if chunk_size is not None and execute is not None and not 1 <= execute <= chunk_size:
        raise ValueError(f"execute must be in 1..chunk_size={chunk_size}, got {execute!r}")
    if episode_timeout is not None and not episode_timeout > 0:
        raise ValueError(f"episode_timeout must be > 0 seconds, got {episode_timeout!r}")


class _Progress:
    """tqdm bar over the episodes to run: count, ETA, successes and errors so far."""

    def __init__(self, total: int, done: int, enabled: bool, verbose: bool):
        from tqdm.auto import tqdm

        interactive = sys.stderr.isatty()
        self.bar = tqdm(total=total + done, initial=done, desc="eval", unit="episode", dynamic_ncols=True,
                        disable=not enabled, mininterval=0.1 if interactive else 30.0)
        self.verbose, self.counts = verbose, {"ok": 0, "fail": 0, "error": 0}

    def update(self, record: dict[str, Any]) -> None:
        status = "error" if record["error"] else ("ok" if record["success"] else "fail")
        self.counts[status] += 1
        if self.verbose:
            note = " (video not written)" if record.get("video_error") else ""
            self.bar.write(f"[{status.upper() if status == 'error' else status}] {record['key']} steps={record['steps']} "
                           f"t={record['time_s']}s{note}")
        self.bar.update(1)
        self.bar.set_postfix(self.counts, refresh=False)

    def close(self) -> None:
        self.bar.close()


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
        verbose: print one line per episode.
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

    Returns:
        The records of ``tasks`` (of this shard, with ``shard``), old and new, in task order.

    Raises:
        SetupMismatchError: see above.
        WorkerStartupError: a worker could not start (the cause is in the message).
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
    if shard is not None:
        k, n = parse_shard(shard)
        write_shard_manifest(results, [t.key for t in tasks], k, n)
        tasks, results = shard_tasks(tasks, k, n), shard_results_path(results, k, n)
    if train_init_states:
        reused = reused_training_states(tasks, train_init_states)
        if reused:
            shown = ", ".join(f"{name}: {states}" for name, states in sorted(reused.items()))
            warnings.warn(f"{sum(map(len, reused.values()))} evaluation episode(s) start from init states the policy "
                          f"was trained on ({shown}); their success measures recall, not generalisation",
                          UserWarning, stacklevel=2)
    this_setup = run_setup(env_options, chunk_size=chunk_size, execute=execute, extra=setup)
    log = EpisodeLog(results)
    recorded = log.records()
    changed = changed_episodes(recorded, [t.key for t in tasks], this_setup)
    if changed and not rerun_changed:
        example = next(iter(changed.values()))
        raise SetupMismatchError(
            f"{results} holds {len(changed)} of these episodes run with another setup ({'; '.join(example)}). "
            "Use another results file, or re-run them with rerun_changed=True (CLI: --rerun-changed); "
            "the new records then supersede the old ones in tables."
        )
    done = {r["key"] for r in recorded if (not retry_errors or r.get("error") is None) and r["key"] not in changed}
    todo = [task for task in tasks if task.key not in done]
    runner_kwargs = dict(env_fn=env_fn, env_options=env_options, chunk_size=chunk_size, execute=execute, video_dir=video_dir,
                         video_keys=None if video_dir is None or videos_per_task is None else video_keys(tasks, videos_per_task))
    runner_kwargs["render_every_step"] = render_every_step
    bar = _Progress(len(todo), len(tasks) - len(todo), progress, verbose)

    def report(record):
        record["setup"] = this_setup
        log.append(record)
        bar.update(record)

    try:
        if num_workers == 0:
            runner = EpisodeRunner(policy if policy is not None else policy_fn(), **runner_kwargs)
            try:
                for task in todo:
                    report(runner.run(task))
            finally:
                runner.close()
        else:
            _run_parallel(todo, policy_fn, runner_kwargs, num_workers, episode_timeout, report)
    finally:
        bar.close()
    by_key = {r["key"]: r for r in log.records()}
    return [by_key[t.key] for t in tasks if t.key in by_key]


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


class _Worker:
    def __init__(self, ctx, policy_fn, runner_kwargs):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker, args=(child, policy_fn, runner_kwargs), daemon=True)
        self.process.start()
        child.close()
        self.task: EvalTask | None = None
        self.started: float | None = None
        self.last_env_key = None
        self.ready = False  # set by the worker's "ready" message, once its policy and runner are built

    def send(self, task: EvalTask) -> None:
        self.task, self.started, self.last_env_key = task, None, task.env_key()
        try:
            self.conn.send(task.to_dict())
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            pass  # the worker is already dead: the main loop sees its exit and reports it (start-up failure or lost episode)

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5)
        self.conn.close()


def _lost_record(task: EvalTask, reason: str, elapsed: float) -> dict[str, Any]:
    return {
        "key": task.key, "benchmark": task.benchmark, "suite": task.suite, "task": task.name or str(task.task_id),
        "task_id": task.task_id, "category": task.category, "episode": task.episode, "seed": task.seed,
        "success": False, "steps": 0, "time_s": round(elapsed, 3), "error": reason, "instruction": None,
    }


def _run_parallel(todo, policy_fn, runner_kwargs, num_workers, episode_timeout, report) -> None:
    ctx = mp.get_context("spawn")  # fork + EGL/MuJoCo contexts do not mix
    pending = list(todo)
    workers = [_Worker(ctx, policy_fn, runner_kwargs) for _ in range(min(num_workers, max(len(pending), 1)))]

    def dispatch(worker):
        if not pending:
            return
        # prefer an episode of the env this worker already holds (no rebuild)
        index = next((i for i, t in enumerate(pending) if t.env_key() == worker.last_env_key), 0)
        worker.send(pending.pop(index))

    try:
        for worker in workers:
            dispatch(worker)
        while any(w.task is not None for w in workers):
            busy = [w for w in workers if w.task is not None]
            wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=1.0)  # wake on a result or a death
            now = time.monotonic()
            for i, worker in enumerate(workers):
                if worker.task is None:
                    continue
                reason = None
                record = None
                # drain even when only the process sentinel fired: a worker can send and then die
                while worker.conn.poll():
                    try:
                        kind, payload = worker.conn.recv()
                    except (EOFError, OSError):
                        break
                    if kind == "ready":
                        worker.ready = True
                    elif kind == "startup_error":
                        raise WorkerStartupError(f"an evaluation worker failed to start; no episode was run by it:\n{payload}")
                    elif kind == "start":
                        worker.started = time.monotonic()
                    else:
                        record = payload
                        break
                if record is not None:
                    worker.task = None
                    report(record)
                    dispatch(worker)
                    continue
                elapsed = 0.0 if worker.started is None else now - worker.started
                alive = worker.process.is_alive()  # read once: a worker dying between two reads was a lost episode
                if not alive and not worker.ready:
                    # died before building its policy (e.g. the factory could not be unpickled/imported)
                    raise WorkerStartupError(
                        f"an evaluation worker exited (code {worker.process.exitcode}) before it was ready; "
                        "no episode was run by it. Its traceback is on stderr above; check that policy_fn and "
                        "env_fn are importable, picklable callables."
                    )
                if not alive:
                    reason = f"worker process died (exit code {worker.process.exitcode}) during the episode"
                elif episode_timeout is not None and worker.started is not None and elapsed > episode_timeout:
                    reason = f"episode exceeded episode_timeout={episode_timeout}s; worker killed"
                if reason is not None:
                    task = worker.task
                    worker.kill()
                    report(_lost_record(task, reason, elapsed))
                    workers[i] = _Worker(ctx, policy_fn, runner_kwargs)
                    dispatch(workers[i])
    finally:
        for worker in workers:
            try:
                if worker.process.is_alive() and worker.task is None:
                    worker.conn.send(None)
                    worker.process.join(10)
            except (OSError, BrokenPipeError):
                pass
            worker.kill()
