"""The learning-rate factor of a step: linear warm-up, then constant or cosine decay."""
from __future__ import annotations

import math
from typing import Callable

__all__ = ["LR_SCHEDULES", "lr_lambda"]

#: ``optim.schedule`` values: after the warm-up, keep the rate or decay it along a half cosine
LR_SCHEDULES = ("constant", "cosine")


def lr_lambda(warmup_steps: int, total_steps: int, schedule: str, min_ratio: float = 0.0,
              warmup_offset: int = 1) -> Callable[[int], float]:
    """Linear warm-up ``(step + warmup_offset) / warmup_steps``, then constant or cosine decay to ``min_ratio``.

    ``warmup_offset=0`` is the authors' factor ``step / warmup_steps`` (the
    first step runs at rate 0).

    Examples:
        >>> f = lr_lambda(2, 10, "cosine")
        >>> [round(f(s), 2) for s in (0, 1, 2, 6, 10)]
        [0.5, 1.0, 1.0, 0.5, 0.0]
        >>> g = lr_lambda(4, 10, "constant", warmup_offset=0)
        >>> [g(s) for s in (0, 1, 3, 4)]
        [0.0, 0.25, 0.75, 1.0]
    """
    if schedule not in LR_SCHEDULES:
        raise ValueError(f"unknown LR schedule {schedule!r}; expected one of {LR_SCHEDULES}")

    def f(step: int) -> float:
        if step < warmup_steps:
            return (step + warmup_offset) / warmup_steps
        if schedule == "constant":
            return 1.0
        progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f
