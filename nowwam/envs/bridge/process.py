"""The user-side end of the simulator bridge: a worker process in another interpreter.

:class:`BridgeProcess` starts ``worker.py`` (next to this file) with a given
Python interpreter, e.g. the one of a separate virtual environment whose numpy
or MuJoCo versions cannot live beside the user's. Calls cross a pair of pipes
as a JSON header plus numpy arrays (:mod:`nowwam.envs.bridge._wire`; never
pickle). Failures are named:

* :class:`InterpreterError`: the interpreter is missing, not executable, or
  lacks what the target needs (its stderr is quoted);
* :class:`WorkerCrashed`: the worker died; its exit code and the tail of its
  stderr are in the message;
* :class:`WorkerTimeout`: no answer within ``timeout`` seconds (sending the
  call counts: a worker that stopped reading cannot block a large call); the
  worker is killed;
* :class:`WorkerCallError`: the call raised inside the worker (the worker
  goes on); its remote traceback is in the message.

Anything else that interrupts an exchange half-way (a ``MemoryError`` while a
reply is read, a ``KeyboardInterrupt``) is re-raised after the worker is
killed: half a message in a pipe cannot be resynchronised, and a later call
must not read the rest of it as its answer.

The worker is stopped by :meth:`BridgeProcess.close`, when the object is
garbage-collected, and at interpreter exit (:func:`weakref.finalize`).
"""
from __future__ import annotations

import collections
import io
import logging
import os
import select
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from nowwam.envs.bridge._wire import ProtocolError, encode_message, read_message
from nowwam.progress import show_if_unhandled

__all__ = [
    "WORKER_SCRIPT",
    "BridgeError",
    "BridgeProcess",
    "InterpreterError",
    "WorkerCallError",
    "WorkerCrashed",
    "WorkerTimeout",
]

#: the worker's stderr lines, when echoed (``echo_stderr=True``)
_worker_log = logging.getLogger("nowwam.envs.bridge.worker")

#: The standalone worker script run by the other interpreter.
WORKER_SCRIPT = Path(__file__).with_name("worker.py")


class BridgeError(RuntimeError):
    """Base class of the bridge's errors."""


class InterpreterError(BridgeError):
    """The worker's interpreter is missing, not runnable, or cannot load the target."""


class WorkerCrashed(BridgeError):
    """The worker process exited unexpectedly."""


class WorkerTimeout(BridgeError):
    """The worker did not answer in time (it is killed)."""


class WorkerCallError(BridgeError):
    """A call raised inside the worker; the worker is still alive."""

    def __init__(self, message: str, remote_type: str = "", remote_traceback: str = ""):
        super().__init__(message)
        self.remote_type, self.remote_traceback = remote_type, remote_traceback


class _StderrTail:
    """Drains the worker's stderr on a thread (a full pipe would block the worker) and keeps its tail."""

    def __init__(self, stream, lines: int = 40, echo: bool = False):
        self.lines: collections.deque[str] = collections.deque(maxlen=lines)
        self.echo = echo
        if isinstance(stream, io.RawIOBase):  # unbuffered pipe: readline would read byte by byte
            stream = io.BufferedReader(stream)
        self.thread = threading.Thread(target=self._drain, args=(stream,), daemon=True)
        self.thread.start()

    def _drain(self, stream) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode("utf-8", "replace").rstrip("\n")
            self.lines.append(line)
            if self.echo:
                _worker_log.info(line)
        stream.close()

    def text(self, wait: float = 0.5) -> str:
        self.thread.join(wait)  # after an exit, let the last lines arrive
        return "\n".join(self.lines) if self.lines else "(nothing on stderr)"


def _shutdown(proc: subprocess.Popen, stdin, grace: float) -> None:
    # also the weakref finalizer: must not reference the BridgeProcess
    if proc.poll() is None:
        try:
            stdin.write(encode_message({"op": "close"}))
            stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    for stream in (proc.stdin, proc.stdout):
        try:
            if stream is not None:
                stream.close()
        except OSError:
            pass


class BridgeProcess:
    """A server object living in a worker process run by another Python interpreter.

    Args:
        python: the worker's interpreter (path or command name on ``PATH``).
        target: ``"file.py:factory"`` or ``"module:factory"`` as the worker
            imports it; ``factory(**init_kwargs)`` returns the server, whose
            ``BRIDGE_METHODS`` tuple names the only methods :meth:`call` reaches.
        init_kwargs: JSON-serialisable keyword arguments of the factory.
        timeout: seconds each call may take before :class:`WorkerTimeout`.
        start_timeout: seconds the start (imports + factory) may take.
        env: extra environment variables of the worker.
        cwd: the worker's working directory.
        echo_stderr: log the worker's stderr lines as they come (logger
            ``nowwam.envs.bridge.worker``, INFO; shown on stderr when the program configured no logging).

    Examples:
        >>> import sys, tempfile, textwrap
        >>> path = tempfile.mkdtemp() + "/double.py"
        >>> _ = open(path, "w").write(textwrap.dedent('''
        ...     class Double:
        ...         BRIDGE_METHODS = ("run",)
        ...         def run(self, x):
        ...             return {"y": x * 2, "n": int(x.size)}
        ... '''))
        >>> with BridgeProcess(sys.executable, f"{path}:Double") as worker:
        ...     out = worker.call("run", x=np.arange(3))
        >>> out["y"].tolist(), out["n"]
        ([0, 2, 4], 3)
    """

    def __init__(
        self,
        python: str | os.PathLike,
        target: str,
        init_kwargs: dict[str, Any] | None = None,
        *,
        timeout: float = 60.0,
        start_timeout: float = 120.0,
        env: dict[str, str] | None = None,
        cwd: str | os.PathLike | None = None,
        echo_stderr: bool = False,
    ):
        if not timeout > 0 or not start_timeout > 0:
            raise ValueError(f"timeout and start_timeout must be > 0 seconds, got {timeout} / {start_timeout}")
        self.python, self.target, self.timeout = str(python), str(target), float(timeout)
        self.info: dict[str, Any] = {}
        self._closed = False
        self._broken = ""  # why the stream was abandoned, for the next call's error
        self._lock = threading.Lock()  # one message exchange at a time
        worker_env = {**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"}
        # the user's PYTHONPATH / PYTHONHOME belong to the user's interpreter, not the simulator's
        for name in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP"):
            if name not in (env or {}):
                worker_env.pop(name, None)
        try:
            self._proc = subprocess.Popen(
                [self.python, str(WORKER_SCRIPT), self.target],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                env=worker_env, cwd=None if cwd is None else str(cwd), bufsize=0,
            )
        except (FileNotFoundError, PermissionError, NotADirectoryError, OSError) as err:
            raise InterpreterError(f"cannot start the worker interpreter {self.python!r}: {err}. "
                                   "Point it at the python of the simulator's virtual environment.") from None
        if echo_stderr:
            show_if_unhandled(_worker_log, sys.stderr)
        self._stderr = _StderrTail(self._proc.stderr, echo=echo_stderr)
        os.set_blocking(self._proc.stdin.fileno(), False)  # see _write
        self._finalizer = weakref.finalize(self, _shutdown, self._proc, self._proc.stdin, 5.0)
        try:
            reply, _ = self._exchange({"op": "init", "kwargs": dict(init_kwargs or {})}, {}, start_timeout, "start")
        except WorkerCrashed as err:
            raise InterpreterError(f"the worker could not start with {self.python!r} (target {self.target}): {err}") from None
        except WorkerTimeout as err:
            raise WorkerTimeout(f"start of {self.target} with {self.python!r}: {err}") from None
        if not reply.get("ok"):
            self.close()
            raise InterpreterError(
                f"{self.python!r} could not build {self.target}: {reply.get('error')}: {reply.get('message')}\n"
                f"--- worker traceback ---\n{reply.get('traceback', '')}"
            )
        self.info = dict(reply.get("info", {}))

    # --- messages -------------------------------------------------------------------------------------
    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return not self._closed and self._proc.poll() is None

    def stderr_tail(self) -> str:
        """The last lines the worker wrote to stderr."""
        return self._stderr.text(wait=0.0)

    def _crash(self, what: str) -> WorkerCrashed:
        try:
            code = self._proc.wait(2)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            code = self._proc.wait(5)
        self._closed = True
        return WorkerCrashed(f"the bridge worker ({self.target}, pid {self._proc.pid}) {what}; exit code {code}.\n"
                             f"--- worker stderr (tail) ---\n{self._stderr.text()}")

    def _write(self, data: bytes, deadline: float) -> None:
        # non-blocking writes under the call's deadline: a message larger than the pipe buffer
        # (64 KiB) to a worker that does not read (stopped, stuck) would otherwise block forever
        fd = self._proc.stdin.fileno()
        view = memoryview(data)
        while view:
            _, ready, _ = select.select([], [fd], [], max(deadline - time.monotonic(), 0.0))
            if not ready:
                raise TimeoutError
            try:
                view = view[os.write(fd, view):]
            except BlockingIOError:  # writable, yet less room than asked for: wait again
                continue

    def _read(self, deadline: float, what: str):
        fd = self._proc.stdout.fileno()

        def read(n: int) -> bytes:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([fd], [], [], max(left, 0.0))
            if not ready:
                raise TimeoutError
            return os.read(fd, n)

        return read_message(read)

    def _abandon(self, why: str) -> None:
        # half a message may sit in either pipe: the stream cannot be trusted again, so the worker goes
        self._broken = why
        self._closed = True
        if self._proc.poll() is None:
            self._proc.kill()
        try:
            self._proc.wait(5)
        except subprocess.TimeoutExpired:
            pass

    def _exchange(self, header: dict, arrays: dict, timeout: float, what: str):
        with self._lock:
            if self._closed:
                reason = f" ({self._broken})" if self._broken else ""
                raise BridgeError(f"the bridge worker ({self.target}) is closed{reason}")
            if self._proc.poll() is not None:
                raise self._crash(f"had exited before {what}")
            deadline = time.monotonic() + timeout
            message = encode_message(header, arrays)  # before anything is sent: its errors leave the stream whole
            try:
                self._write(message, deadline)
                del message
                return self._read(deadline, what)
            except TimeoutError:
                self._abandon(f"timed out during {what}")
                raise WorkerTimeout(f"the bridge worker ({self.target}, pid {self._proc.pid}) gave no answer to "
                                    f"{what} within {timeout:g} s and was killed.\n"
                                    f"--- worker stderr (tail) ---\n{self._stderr.text()}") from None
            except (BrokenPipeError, EOFError):
                raise self._crash(f"died during {what}") from None
            except ProtocolError as err:
                self._proc.kill()
                raise self._crash(f"sent a corrupted message during {what} ({err})") from None
            except BaseException as err:
                # MemoryError, KeyboardInterrupt...: part of a message may be unsent or unread
                self._abandon(f"killed after {type(err).__name__} during {what}")
                raise

    def call(self, method: str, *, timeout: float | None = None, **kwargs: Any) -> dict[str, Any]:
        """``server.method(**kwargs)`` in the worker; numpy arrays travel as arrays, the rest as JSON.

        Returns:
            The server's result dict (arrays as numpy arrays), ``{"value": x}``
            for a non-dict result, ``{}`` for ``None``.
        """
        arrays = {k: v for k, v in kwargs.items() if isinstance(v, np.ndarray)}
        values = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in kwargs.items() if k not in arrays}
        reply, out = self._exchange({"op": "call", "method": method, "kwargs": values}, arrays,
                                    self.timeout if timeout is None else float(timeout), f"call {method!r}")
        if not reply.get("ok"):
            raise WorkerCallError(f"{method} failed in the bridge worker ({self.target}): {reply.get('error')}: "
                                  f"{reply.get('message')}\n--- worker traceback ---\n{reply.get('traceback', '')}",
                                  str(reply.get("error", "")), str(reply.get("traceback", "")))
        return {**reply.get("values", {}), **out}

    def close(self) -> None:
        """Ask the worker to close its server and exit (killed after 5 s); idempotent."""
        if not self._closed:
            self._closed = True
            self._finalizer()

    def __enter__(self) -> "BridgeProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"BridgeProcess(python={self.python!r}, target={self.target!r}, pid={self._proc.pid}, alive={self.alive})"
