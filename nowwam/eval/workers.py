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
from collections.abc import Callable
from multiprocessing.connection import wait
from typing import Any

import torch

from nowwam.eval.episode import EpisodeRunner
from nowwam.eval.identity import weights_digest
from nowwam.eval.records import episode_record
from nowwam.eval.tasks import EvalTask

__all__ = ["WorkerPool", "WorkerStartupError"]


class WorkerStartupError(RuntimeError):
    """A worker process failed before running any episode (policy factory, import, env setup)."""


def _worker(conn, policy_fn, runner_kwargs, policy_check=None) -> None:
    # each worker owns one MuJoCo/EGL context and one policy instance
    torch.set_num_threads(1)
    try:
        policy = policy_fn()
        if policy_check is not None:
            try:
                policy_check(policy)
            except ValueError as err:  # a refusal, not a crash: the parent raises it as the in-process run would
                conn.send(("refused", str(err)))
                conn.close()
                return
        digest = weights_digest(policy)  # the parent checks that every worker runs the same weights
        runner = EpisodeRunner(policy, **runner_kwargs)
    except BaseException as err:  # noqa: BLE001 - reported to the parent, which stops the run
        conn.send(("startup_error", "".join(traceback.format_exception(type(err), err, err.__traceback__))))
        conn.close()
        return
    conn.send(("ready", digest))
    while True:
        message = conn.recv()
        if message is None:
            break
        conn.send(("start", None))  # the episode clock starts now, not at spawn/import time
        conn.send(("done", runner.run(EvalTask(**message))))
    runner.close()


class _Worker:
    def __init__(self, ctx, policy_fn, runner_kwargs, policy_check=None):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker, args=(child, policy_fn, runner_kwargs, policy_check), daemon=True)
        self.process.start()
        child.close()
        self.task: EvalTask | None = None
        self.started: float | None = None
        self.last_env_key = None
        self.ready = False  # set by the worker's "ready" message, once its policy and runner are built
        self.digest: str | None = None  # the weights digest of its policy, sent with "ready"

    def send(self, task: EvalTask) -> None:
        self.task, self.started, self.last_env_key = task, None, task.env_key()
        try:
            self.conn.send(task.to_dict())
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            pass  # already dead: the main loop sees its exit and reports it (start-up failure or lost episode)

    def receive(self, expected_digest: str | None) -> dict[str, Any] | None:
        """Drain the worker's messages; its finished record, if one came.

        Drained even when only the process sentinel fired: a worker can send and then die.

        Raises:
            WorkerStartupError: the worker failed to build its policy, or built other
                weights than ``expected_digest``.
            ValueError: the pool's ``policy_check`` refused the policy the worker built.
        """
        while self.conn.poll():
            try:
                kind, payload = self.conn.recv()
            except (EOFError, OSError):
                break
            if kind == "ready":
                self.ready, self.digest = True, payload
                if expected_digest is not None and payload != expected_digest:
                    raise WorkerStartupError(
                        f"an evaluation worker built a policy with other weights (digest {str(payload)[:12]}) than "
                        f"the run's ({expected_digest[:12]}): policy_fn must build the same weights at every call "
                        "(seed it, or load a checkpoint)")
            elif kind == "refused":  # the policy check refused the policy the worker built
                raise ValueError(payload)
            elif kind == "startup_error":
                raise WorkerStartupError(f"an evaluation worker failed to start; no episode was run by it:\n{payload}")
            elif kind == "start":
                self.started = time.monotonic()
            else:
                return payload
        return None

    def check_alive(self) -> bool:
        """Whether the process lives (read once: one that dies between two reads lost its episode).

        Raises:
            WorkerStartupError: it died before it was ready (e.g. the factory could not be unpickled).
        """
        alive = self.process.is_alive()
        if not alive and not self.ready:
            raise WorkerStartupError(
                f"an evaluation worker exited (code {self.process.exitcode}) before it was ready; "
                "no episode was run by it. Its traceback is on stderr above; check that policy_fn and "
                "env_fn are importable, picklable callables."
            )
        return alive

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5)
        self.conn.close()


def _lost_record(task: EvalTask, reason: str, elapsed: float) -> dict[str, Any]:
    return episode_record(task, time_s=round(elapsed, 3), error=reason)


class WorkerPool:
    """``num_workers`` evaluation processes, each building its own policy from ``policy_fn``.

    Started before the run's checks, so :meth:`wait_ready` can tell the run which
    weights its workers hold (the digest the records carry) without building a
    copy of the policy in this process.

    Args:
        policy_fn: a picklable zero-argument policy factory.
        runner_kwargs: the :class:`~nowwam.eval.episode.EpisodeRunner` arguments.
        num_workers: processes to start.
        policy_check: ``policy_check(policy)``, run in each worker on the policy it built (e.g. a
            :class:`~nowwam.eval.policy_checks.PolicyCheck`); its ``ValueError`` is raised again here by
            :meth:`wait_ready`, with its message, before any episode runs.
    """

    def __init__(self, policy_fn, runner_kwargs: dict[str, Any], num_workers: int,
                 policy_check: Callable[[Any], None] | None = None) -> None:
        self._ctx = mp.get_context("spawn")  # fork + EGL/MuJoCo contexts do not mix
        self._policy_fn, self._runner_kwargs, self._policy_check = policy_fn, runner_kwargs, policy_check
        self.digest: str | None = None
        self.workers = [self._spawn() for _ in range(max(num_workers, 1))]

    def _spawn(self) -> _Worker:
        return _Worker(self._ctx, self._policy_fn, self._runner_kwargs, self._policy_check)

    def wait_ready(self, expected_digest: str | None = None) -> str | None:
        """Wait until every worker has built its policy; the weights digest they all hold.

        Args:
            expected_digest: the digest every worker must hold (``None``: they must only agree).

        Raises:
            WorkerStartupError: a worker could not start, two built different weights, or one
                built other weights than ``expected_digest``.
            ValueError: the pool's ``policy_check`` refused a worker's policy.
        """
        while not all(w.ready for w in self.workers):
            pending = [w for w in self.workers if not w.ready]
            wait([w.conn for w in pending] + [w.process.sentinel for w in pending], timeout=1.0)
            for worker in pending:
                worker.receive(expected_digest)
                worker.check_alive()
        digests = sorted({str(w.digest) for w in self.workers})
        if len(digests) > 1:
            raise WorkerStartupError(f"evaluation workers built policies with different weights (digests "
                                     f"{', '.join(d[:12] for d in digests)}): policy_fn must build the same weights "
                                     "at every call (seed it, or load a checkpoint)")
        self.digest = self.workers[0].digest
        return self.digest

    def run(self, todo, episode_timeout: float | None, report, expected_digest: str | None = None) -> None:
        """Run ``todo`` on the workers, handing each finished record to ``report``; then stop them.

        A worker that dies or exceeds ``episode_timeout`` during an episode has that episode
        reported as an error and is replaced (the replacement must hold ``expected_digest``).
        """
        expected = expected_digest if expected_digest is not None else self.digest
        pending = list(todo)
        workers = self.workers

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
                wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=1.0)  # a result or a death
                now = time.monotonic()
                for i, worker in enumerate(workers):
                    if worker.task is None:
                        continue
                    record = worker.receive(expected)
                    if record is not None:
                        worker.task = None
                        report(record)
                        dispatch(worker)
                        continue
                    reason = None
                    elapsed = 0.0 if worker.started is None else now - worker.started
                    if not worker.check_alive():
                        reason = f"worker process died (exit code {worker.process.exitcode}) during the episode"
                    elif episode_timeout is not None and worker.started is not None and elapsed > episode_timeout:
                        reason = f"episode exceeded episode_timeout={episode_timeout}s; worker killed"
                    if reason is not None:
                        task = worker.task
                        worker.kill()
                        report(_lost_record(task, reason, elapsed))
                        workers[i] = self._spawn()
                        dispatch(workers[i])
        finally:
            self.close()

    def close(self) -> None:
        """Stop every worker (an idle one is asked to exit first, so its env closes cleanly)."""
        for worker in self.workers:
            try:
                if worker.process.is_alive() and worker.task is None:
                    worker.conn.send(None)
                    worker.process.join(10)
            except (OSError, BrokenPipeError):
                pass
            worker.kill()
