"""Evaluation worker processes: one simulator and one policy each, a dead or hung worker replaced.

A worker that dies (segfault, OOM kill) or exceeds ``episode_timeout`` during
an episode has that episode recorded as an error and is replaced; a worker that
cannot *start* (its policy factory or an import fails) stops the run with
:class:`WorkerStartupError` naming the cause, before any episode is burnt.
Workers are ``spawn``-ed: they inherit no descriptor of the parent (the results
file's lock stays the parent's alone) and write nothing themselves; every
record goes back to the parent, which appends it to the log.
"""
from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from multiprocessing.connection import wait
from typing import Any

import torch

from nowwam.eval.episode import EpisodeRunner
from nowwam.eval.tasks import EvalTask

__all__ = ["WorkerStartupError", "run_parallel"]


class WorkerStartupError(RuntimeError):
    """A worker process failed before running any episode (policy factory, import, env setup)."""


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


def run_parallel(todo, policy_fn, runner_kwargs, num_workers, episode_timeout, report) -> None:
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
