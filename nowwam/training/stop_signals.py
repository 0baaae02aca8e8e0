"""Stop a training run cleanly on SIGTERM / SIGINT (a scheduler's pre-emption, Ctrl-C).

While :meth:`~nowwam.training.Trainer.train` runs, :func:`stop_on_signals` replaces the SIGTERM and
SIGINT handlers with one that only *records* the signal; the loop checks the record at the next step
boundary, saves a checkpoint there and raises :class:`TrainingInterrupted`. A signal therefore
never cuts a step or a checkpoint write in half, and at most the step in flight is redone on resume.
A second signal of either kind acts as it did before (the first one put the old handlers back), so a
stuck run can still be killed with a second Ctrl-C.

Handlers can only be set in the main thread: elsewhere :func:`stop_on_signals` changes nothing (the
signals keep their old behaviour).
"""
from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = ["STOP_SIGNALS", "StopRequest", "TrainingInterrupted", "stop_on_signals"]

#: the signals that stop training at the next step boundary (with a checkpoint)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class TrainingInterrupted(SystemExit):
    """Training stopped by a signal after saving a checkpoint; rerun the same command to resume.

    A :class:`SystemExit`: a script that lets it through exits without a traceback, with exit code
    ``128 + signal number`` (143 for SIGTERM, 130 for SIGINT, the shell's codes for a run ended by
    that signal), so a job script can tell a pre-empted run from a finished one, and nothing after
    ``train()`` (an evaluation of unfinished weights) runs by accident.

    Attributes:
        signum: the signal received.
        step: the step the run stopped at (the checkpoint's step).
        checkpoint: the checkpoint written (None on ranks that write none).
    """

    def __init__(self, signum: int, step: int, checkpoint: Path | None) -> None:
        super().__init__(128 + int(signum))
        self.signum, self.step, self.checkpoint = int(signum), int(step), checkpoint

    def __str__(self) -> str:
        return (f"stopped by {signal.Signals(self.signum).name} at step {self.step}; checkpoint "
                f"{self.checkpoint}; run the same command again (train.resume=true) to resume from it")


class StopRequest:
    """The signal received while :func:`stop_on_signals` is active (``signum`` is 0 until one arrives)."""

    def __init__(self) -> None:
        self.signum = 0

    @property
    def requested(self) -> bool:
        return self.signum != 0


@contextlib.contextmanager
def stop_on_signals(signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[StopRequest]:
    """Record ``signals`` instead of acting on them while inside; the old handlers come back after.

    Yields:
        The :class:`StopRequest` the handler fills in.

    Examples:
        >>> import os
        >>> with stop_on_signals() as stop:
        ...     os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt: recorded
        >>> stop.requested, signal.getsignal(signal.SIGINT) is signal.default_int_handler
        (True, True)
    """
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop  # signal.signal() works only in the main thread; leave the handlers alone
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def restore() -> None:
        for s, handler in previous.items():
            # None: a handler set outside Python, which cannot be reinstalled; the default is closest
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)

    def record(signum: int, frame) -> None:
        stop.signum = signum
        restore()  # a second signal acts as before: a stuck run can still be stopped at once

    for s in signals:
        signal.signal(s, record)
    try:
        yield stop
    finally:
        restore()
