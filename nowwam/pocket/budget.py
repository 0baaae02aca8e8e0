"""A wall-clock *or* step budget for the pocket trainers, and the learning rate that follows it.

The pocket VAE and DiT train "for N minutes on whatever machine this is", so
their schedules run on the fraction of the budget spent, not on a step count
fixed in advance.
"""
from __future__ import annotations

import math
import time

__all__ = ["Budget", "cosine_to_tenth"]


class Budget:
    """Progress through ``minutes`` of wall clock or ``max_steps`` steps, whichever ends first.

    Examples:
        >>> b = Budget(minutes=0, max_steps=4)
        >>> [b.progress(step) for step in range(5)]
        [0.0, 0.25, 0.5, 0.75, None]
    """

    def __init__(self, minutes: float, max_steps: int | None = None) -> None:
        self.seconds = minutes * 60.0 if minutes > 0 else math.inf
        self.max_steps = max_steps
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def progress(self, step: int) -> float | None:
        """The fraction of the budget spent before ``step``, or None once it is spent."""
        elapsed = self.elapsed()
        if elapsed >= self.seconds or (self.max_steps is not None and step >= self.max_steps):
            return None
        by_time = elapsed / self.seconds if self.seconds < math.inf else 0.0
        by_steps = step / self.max_steps if self.max_steps else 0.0
        return min(1.0, max(by_time, by_steps))


def cosine_to_tenth(lr: float, progress: float) -> float:
    """Cosine decay from ``lr`` to ``lr / 10`` over the budget.

    Examples:
        >>> cosine_to_tenth(1.0, 0.0), round(cosine_to_tenth(1.0, 1.0), 6)
        (1.0, 0.1)
    """
    return lr * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))
