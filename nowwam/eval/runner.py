"""Run a TorchRL policy over a list of :class:`~nowwam.eval.EvalTask` episodes.

* chunked execution: the policy returns an action chunk
  (``("vla_action", "chunk")``, ``[*B, chunk, action_dim]``) and
  :class:`~torchrl.modules.MultiStepActorWrapper` executes ``execute`` of its
  ``chunk_size`` actions before re-planning (NowWAM: 12 of 16);
* one JSON line per finished episode in an :class:`~nowwam.eval.EpisodeLog`,
  so a killed run resumes where it stopped;
* an exception while building or stepping an env becomes an ``error`` record
  and the run goes on; with worker processes, a worker that dies (segfault,
  OOM kill, timeout) is recorded the same way and replaced;
* optional per-episode videos;
* render only what is read: the LIBERO / LIBERO-Plus envs render their
  cameras only at the replanning steps (every ``execute`` steps), unless a
  video is recorded or ``render_every_step=True`` (see
  :mod:`nowwam.envs.frame_gate`); every policy call checks that the frame it
  reads was rendered.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import re
import time
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import BatchSizeTransform, InitTracker, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from nowwam.eval.records import EpisodeLog
from nowwam.eval.tasks import EvalTask, make_task_env
from nowwam.keys import IMAGE_KEY, INSTRUCTION_KEY, WRIST_IMAGE_KEY

__all__ = ["EpisodeRunner", "chunked", "evaluate"]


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
        self.max_steps = max_steps
        self._env = None
        self._env_key = None

    def _get_env(self, task: EvalTask):
        if self._env is not None and self._env_key == task.env_key():
            base = self._env.base_env
            if hasattr(base, "init_state_id"):
                base.init_state_id = int(task.episode)
                return self._env
        self.close()
        env = self.env_fn(task, **self.env_options)
        if not isinstance(env, TransformedEnv):
            env = TransformedEnv(env)
        if env.batch_size == torch.Size([]):
            # MultiStepActorWrapper caches chunks with a batch dim: give the env one
            env.append_transform(BatchSizeTransform(reshape_fn=_add_batch_dim))
        env.append_transform(InitTracker())
        self._schedule_frames(env)
        self._env, self._env_key = env, task.env_key()
        return env

    def _schedule_frames(self, env) -> None:
        from nowwam.envs.frame_gate import schedule_frame_reads

        if self._frame_check is None:
            return
        on_read = self.video_dir is None and schedule_frame_reads(env, self._read_every)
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
            env.set_seed(task.seed)
            torch.manual_seed(task.seed)
            limit = getattr(env.base_env, "max_episode_steps", None) or self.max_steps
            policy = _FitAction(self.policy, tuple(env.action_spec.shape))
            with torch.no_grad():
                rollout = env.rollout(limit, policy, break_when_any_done=True)
            record["steps"] = int(rollout.shape[-1])
            record["success"] = bool(rollout["next", "success"].any()) if ("next", "success") in rollout.keys(True) else False
            if INSTRUCTION_KEY in rollout.keys():
                instruction = rollout.reshape(-1)[0].get(INSTRUCTION_KEY)
                instruction = getattr(instruction, "data", instruction)  # NonTensorData -> str
                record["instruction"] = instruction if isinstance(instruction, str) else str(instruction)
            if self.video_dir is not None:
                record["video"] = str(self._save_video(task, rollout))
        except Exception as err:  # noqa: BLE001 - isolate the failing env, keep the run going
            record["error"] = _error_text(err)
            self.close()
        record["time_s"] = round(time.perf_counter() - start, 3)
        return record

    def _save_video(self, task: EvalTask, rollout) -> Path:
        from nowwam.eval.video import save_video

        keys = rollout["next"].keys(True)
        frames = rollout["next", *IMAGE_KEY]
        if WRIST_IMAGE_KEY in keys:
            frames = torch.cat([frames, rollout["next", *WRIST_IMAGE_KEY]], -1)
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", task.key)[:200]
        return save_video(frames.reshape(-1, *frames.shape[-3:]), self.video_dir / f"{name}.mp4")


def _worker(conn, policy_fn, runner_kwargs) -> None:
    # each worker owns one MuJoCo/EGL context and one policy instance
    torch.set_num_threads(1)
    runner = EpisodeRunner(policy_fn(), **runner_kwargs)
    while True:
        message = conn.recv()
        if message is None:
            break
        conn.send(("start", None))  # the episode clock starts now, not at spawn/import time
        conn.send(("done", runner.run(EvalTask(**message))))
    runner.close()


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
    retry_errors: bool = False,
    episode_timeout: float | None = None,
    verbose: bool = False,
    render_every_step: bool = False,
) -> list[dict[str, Any]]:
    """Evaluate a policy on ``tasks``, appending one record per episode to ``results``.

    Episodes already in ``results`` are skipped (``retry_errors=True`` re-runs
    the ones that failed with an error).

    Args:
        tasks: the episodes.
        results: the ``.jsonl`` log.
        policy: the policy, for ``num_workers=0`` (in-process).
        policy_fn: a picklable zero-argument factory of the policy; required
            for ``num_workers > 0`` (each worker builds its own).
        env_fn: picklable ``env_fn(task, **env_options)``.
        env_options: extra env kwargs (e.g. ``{"image_size": 224, "max_steps": "authors"}``).
        num_workers: worker processes (0: run here).
        chunk_size / execute: chunk execution (16 / 12 for NowWAM).
        video_dir: save one video per episode.
        retry_errors: re-run episodes recorded with an error.
        episode_timeout: seconds after which a worker's episode is killed and
            recorded as an error (workers only).
        verbose: print one line per episode.
        render_every_step: render the cameras at every step, not only at the
            replanning steps the policy reads (results are the same; slower).

    Returns:
        The records of ``tasks`` (old and new), in task order.
    """
    if (policy is None) == (policy_fn is None):
        raise ValueError("pass exactly one of policy= (in-process) or policy_fn= (picklable factory)")
    if num_workers > 0 and policy_fn is None:
        raise ValueError("num_workers > 0 needs policy_fn=, a picklable factory building the policy in each worker")
    log = EpisodeLog(results)
    done = log.done_keys(include_errors=not retry_errors)
    seen: set[str] = set()
    todo = []
    for task in tasks:
        if task.key not in done and task.key not in seen:
            todo.append(task)
            seen.add(task.key)
    runner_kwargs = dict(env_fn=env_fn, env_options=env_options, chunk_size=chunk_size, execute=execute, video_dir=video_dir)
    runner_kwargs["render_every_step"] = render_every_step

    def report(record):
        log.append(record)
        if verbose:
            status = "ERROR" if record["error"] else ("ok" if record["success"] else "fail")
            print(f"[{status}] {record['key']} steps={record['steps']} t={record['time_s']}s", flush=True)

    if num_workers == 0:
        runner = EpisodeRunner(policy if policy is not None else policy_fn(), **runner_kwargs)
        try:
            for task in todo:
                report(runner.run(task))
        finally:
            runner.close()
    else:
        _run_parallel(todo, policy_fn, runner_kwargs, num_workers, episode_timeout, report)
    by_key = {r["key"]: r for r in log.records()}
    return [by_key[t.key] for t in tasks if t.key in by_key]


class _Worker:
    def __init__(self, ctx, policy_fn, runner_kwargs):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker, args=(child, policy_fn, runner_kwargs), daemon=True)
        self.process.start()
        child.close()
        self.task: EvalTask | None = None
        self.started: float | None = None
        self.last_env_key = None

    def send(self, task: EvalTask) -> None:
        self.task, self.started, self.last_env_key = task, None, task.env_key()
        self.conn.send(task.to_dict())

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
            ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=1.0)
            now = time.monotonic()
            for i, worker in enumerate(workers):
                if worker.task is None:
                    continue
                reason = None
                record = None
                while worker.conn in ready and worker.conn.poll():
                    try:
                        kind, payload = worker.conn.recv()
                    except (EOFError, OSError):
                        break
                    if kind == "start":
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
                if not worker.process.is_alive():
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
