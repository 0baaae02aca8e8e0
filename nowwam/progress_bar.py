"""A progress bar on a terminal, plain lines at a sane interval in a log file.

tqdm redraws its bar with carriage returns many times a second. On a terminal that is
what one wants; in a CI log or a cluster job's output file it leaves thousands of
half-lines (or, with a long ``mininterval``, one bar line that says nothing for minutes).
:func:`progress_bar` keeps tqdm for a terminal and, when the stream is not one, returns a
:class:`LineProgress` with the same small interface (``update``, ``set_postfix``,
``set_postfix_str``, ``close``) that prints a whole line every ``every_s`` seconds or
every ``every_fraction`` of the total, whichever comes first, and a last line at close.

Examples:
    >>> import io
    >>> out = io.StringIO()  # not a terminal: plain lines
    >>> bar = progress_bar(total=4, desc="toy", unit="step", stream=out, every_fraction=0.5)
    >>> for i in range(4):
    ...     bar.update(1)
    ...     bar.set_postfix(loss=f"{1 / (i + 1):.2f}")
    >>> bar.close()
    >>> [line.split(" [")[0].split(" in ")[0] for line in out.getvalue().splitlines()]
    ['toy: 2/4 step (50%)', 'toy: 4/4 step (100%)', 'toy: done, 4/4 step']
    >>> "loss=0.25" in out.getvalue().splitlines()[-1]  # the closing line shows the last postfix
    True
"""
from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO

__all__ = ["LineProgress", "progress_bar"]


def _is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or file-like stream without isatty
        return False


def _duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class LineProgress:
    """tqdm's interface for a log file: a whole line at most every ``every_s`` s or ``every_fraction`` of the total.

    Args:
        iterable: iterate over it, one unit per item (as ``tqdm(iterable)``); closes at the end.
        total: number of units (default ``len(iterable)``), or ``None`` when unknown (then only the
            time interval applies).
        desc: what is counted, printed at the start of each line.
        unit: the unit's name.
        initial: units already done (a resumed run); the rate counts only new ones.
        stream: where the lines go (default ``sys.stderr``, as tqdm).
        every_s: the longest silence between two lines.
        every_fraction: a line at each crossing of this share of ``total``.
        disable: print nothing (another rank, ``progress=False``).
    """

    def __init__(self, iterable: Iterable[Any] | None = None, total: int | None = None, desc: str = "",
                 unit: str = "it", initial: int = 0, stream: TextIO | None = None, every_s: float = 30.0,
                 every_fraction: float = 0.1, disable: bool = False) -> None:
        if not every_s > 0 or not 0 < every_fraction <= 1:
            raise ValueError(f"LineProgress: every_s must be > 0 and every_fraction in (0, 1], "
                             f"got {every_s!r} and {every_fraction!r}")
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable = iterable
        self.total, self.desc, self.unit, self.disable = total, desc, unit, disable
        self.n = self._start = int(initial)
        self.stream = stream
        self.every_s, self.every_fraction = float(every_s), float(every_fraction)
        self._t0 = self._last_t = time.monotonic()
        self._last_step = self._step_of(self.n)
        self._postfix = ""
        self._closed = False

    def _step_of(self, n: int) -> int:
        if not self.total:
            return 0
        return int(n / (self.total * self.every_fraction) + 1e-9)

    def _line(self) -> str:
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        share = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        elapsed = time.monotonic() - self._t0
        rate = (self.n - self._start) / elapsed if elapsed > 0 else 0.0
        timing = f"[{_duration(elapsed)}, {rate:.3g} {self.unit}/s"
        if self.total and rate > 0 and self.n < self.total:
            timing += f", ETA {_duration((self.total - self.n) / rate)}"
        timing += "]"
        postfix = f" {self._postfix}" if self._postfix else ""
        return f"{self.desc}: {count} {self.unit}{share} {timing}{postfix}"

    def _print(self, text: str) -> None:
        # a progress device, as tqdm is: it writes to its stream, not through logging
        stream = self.stream if self.stream is not None else sys.stderr
        stream.write(text + "\n")
        stream.flush()

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("LineProgress: nothing to iterate over (built without an iterable)")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more units; print a line if an interval or a share boundary was crossed."""
        self.n += int(n)
        if self.disable:
            return
        now, step = time.monotonic(), self._step_of(self.n)
        if step != self._last_step or now - self._last_t >= self.every_s:
            self._last_step, self._last_t = step, now
            self._print(self._line())

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True, **kwargs: Any) -> None:
        """Values shown at the end of the next line (as tqdm's ``set_postfix``); ``refresh`` is accepted and ignored."""
        items = dict(ordered_dict or {}, **kwargs)
        self._postfix = " ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        """Text shown at the end of the next line (as tqdm's ``set_postfix_str``)."""
        self._postfix = str(s)

    def write(self, s: str) -> None:
        """A line of its own (as ``tqdm.write``)."""
        if not self.disable:
            self._print(s)

    def close(self) -> None:
        """The last line: the count reached, the time taken, the last postfix (once)."""
        if self._closed:
            return
        self._closed = True
        if self.disable:
            return
        elapsed = time.monotonic() - self._t0
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        postfix = f" {self._postfix}" if self._postfix else ""
        self._print(f"{self.desc}: done, {count} {self.unit} in {_duration(elapsed)}{postfix}")

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress_bar(iterable: Iterable[Any] | None = None, total: int | None = None, desc: str = "", unit: str = "it",
                 initial: int = 0, disable: bool = False, stream: TextIO | None = None, every_s: float = 30.0,
                 every_fraction: float = 0.1, **tqdm_kwargs: Any) -> Any:
    """A tqdm bar when ``stream`` (default ``sys.stderr``) is a terminal, else a :class:`LineProgress`.

    Args:
        iterable, total, desc, unit, initial, disable: as tqdm's (``for x in progress_bar(items)`` works).
        stream: where progress goes; its ``isatty()`` decides between the two.
        every_s, every_fraction: the plain lines' interval (see :class:`LineProgress`).
        **tqdm_kwargs: passed to tqdm on a terminal only (``dynamic_ncols``, ``unit_scale``, ...).
    """
    target = stream if stream is not None else sys.stderr
    if _is_terminal(target):
        from tqdm.auto import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, disable=disable, file=target,
                    **tqdm_kwargs)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, initial=initial, stream=stream, every_s=every_s,
                        every_fraction=every_fraction, disable=disable)
