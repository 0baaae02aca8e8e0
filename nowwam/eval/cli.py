"""argparse value types shared by the evaluation entry points (each names the allowed values)."""
from __future__ import annotations

import argparse

from nowwam.eval.shard import parse_shard
from nowwam.renamed import renamed_value

__all__ = ["int_at_least", "parse_init_states", "parse_max_steps", "positive_float", "shard_arg"]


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


def parse_init_states(text: str) -> list[int]:
    """An argparse ``type=`` for ``--init-states``: ``"10-29"``, ``"3"`` or ``"1,4,7-9"`` -> the indices.

    Examples:
        >>> parse_init_states("10-12"), parse_init_states("1,4,7-8")
        ([10, 11, 12], [1, 4, 7, 8])
        >>> parse_init_states("12-10")
        Traceback (most recent call last):
        argparse.ArgumentTypeError: expected init states like 10-29, 3 or 1,4,7-9 (each range low-high with low <= high), got '12-10'
    """
    out: list[int] = []
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            first, last = int(low), int(high if dash else low)
        except ValueError:
            first, last = 1, 0
        if first < 0 or last < first:
            raise argparse.ArgumentTypeError(f"expected init states like 10-29, 3 or 1,4,7-9 (each range low-high "
                                             f"with low <= high), got {text!r}")
        out.extend(range(first, last + 1))
    return out


def shard_arg(text: str) -> tuple[int, int]:
    """An argparse ``type=`` for ``--shard K/N``."""
    try:
        return parse_shard(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
