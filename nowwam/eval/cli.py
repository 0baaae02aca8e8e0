"""argparse value types shared by the evaluation entry points (each names the allowed values)."""
from __future__ import annotations

import argparse
from collections.abc import Iterable

from nowwam.eval.benchmarks.robocasa import ROBOCASA_MAX_EPISODES, ROBOCASA_MAX_SEED  # noqa: F401  (re-exported)
from nowwam.eval.shard import parse_shard
from nowwam.renamed import renamed_value

__all__ = ["int_at_least", "init_state_ranges", "expand_init_states", "parse_init_states", "parse_max_steps",
           "positive_float", "shard_arg", "ROBOCASA_MAX_EPISODES", "ROBOCASA_MAX_SEED"]


def int_at_least(minimum: int, maximum: int | None = None):
    """An argparse ``type=`` accepting integers in ``minimum..maximum``.

    Examples:
        >>> int_at_least(1)("3")
        3
        >>> int_at_least(1)("0")
        Traceback (most recent call last):
        argparse.ArgumentTypeError: must be >= 1, got 0
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            allowed = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {value}")
        return value

    return parse


def positive_float(text: str) -> float:
    """An argparse ``type=`` accepting numbers > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def parse_max_steps(text: str) -> str | int:
    """A name of :data:`~nowwam.envs.step_limits.STEP_LIMITS` (``standard`` | ``long``) or a positive int.

    Examples:
        >>> parse_max_steps("long"), parse_max_steps("50")
        ('long', 50)
    """
    from nowwam.envs.step_limits import RENAMED_STEP_LIMITS, STEP_LIMIT_NAMES

    text = renamed_value(text, RENAMED_STEP_LIMITS, "--max-steps")
    if text in STEP_LIMIT_NAMES:
        return text
    try:
        value = int(text)
    except ValueError:
        names = ", ".join(map(repr, STEP_LIMIT_NAMES))
        raise argparse.ArgumentTypeError(f"expected {names} or a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def init_state_ranges(text: str) -> list[range]:
    """An argparse ``type=`` for ``--init-states``: ``"10-29"``, ``"3"`` or ``"1,4,7-9"`` -> ranges, not yet expanded.

    Kept as ranges so that :func:`expand_init_states` checks them against the
    benchmark before a single index is listed (``0-999999999`` is refused,
    not materialised).

    Examples:
        >>> init_state_ranges("1,4,7-9")
        [range(1, 2), range(4, 5), range(7, 10)]
        >>> init_state_ranges("12-10")
        Traceback (most recent call last):
        argparse.ArgumentTypeError: expected init states like 10-29, 3 or 1,4,7-9 (each range low-high with low <= high), got '12-10'
    """
    out: list[range] = []
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            first, last = int(low), int(high if dash else low)
        except ValueError:
            first, last = 1, 0
        if first < 0 or last < first:
            raise argparse.ArgumentTypeError(f"expected init states like 10-29, 3 or 1,4,7-9 (each range low-high "
                                             f"with low <= high), got {text!r}")
        out.append(range(first, last + 1))
    return out


def expand_init_states(specs: Iterable[Iterable[range]], benchmark: str = "libero") -> list[int]:
    """The sorted distinct indices of ``--init-states`` values, checked against ``benchmark`` before listing them.

    The rule is the benchmark's own (:meth:`~nowwam.eval.benchmarks.Benchmark.check_init_states`):
    LIBERO stores 50 init states per task; RoboCasa's episode ``k`` resets with seed ``k``, so what
    is bounded is the seed and the count per task; LIBERO-Plus has one trial per task and takes none.

    Raises:
        ValueError: naming the flag, the range and the count, before anything is allocated.

    Examples:
        >>> expand_init_states([init_state_ranges("10-12"), init_state_ranges("11,20")])
        [10, 11, 12, 20]
        >>> expand_init_states([init_state_ranges("0-999999999")])
        Traceback (most recent call last):
        ...
        ValueError: --init-states 0-999999999: LIBERO stores 50 init states per task (0..49)
    """
    from nowwam.eval.benchmarks import BENCHMARKS

    if benchmark not in BENCHMARKS:
        raise ValueError(f"--init-states: unknown benchmark {benchmark!r}")
    ranges = sorted((r for spec in specs for r in spec), key=lambda r: r.start)
    BENCHMARKS[benchmark].check_init_states(ranges)  # each benchmark's own rule (nowwam/eval/benchmarks/)
    return sorted({i for r in ranges for i in r})


def parse_init_states(text: str, benchmark: str = "libero") -> list[int]:
    """``"10-29"``, ``"3"`` or ``"1,4,7-9"`` -> the indices, within ``benchmark``'s (see :func:`expand_init_states`).

    Examples:
        >>> parse_init_states("10-12"), parse_init_states("1,4,7-8")
        ([10, 11, 12], [1, 4, 7, 8])
    """
    try:
        return expand_init_states([init_state_ranges(text)], benchmark)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def shard_arg(text: str) -> tuple[int, int]:
    """An argparse ``type=`` for ``--shard K/N``."""
    try:
        return parse_shard(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
