"""Schedules for loss coefficients (e.g. warm up ``lambda_vis``).

TorchRL's parameter schedulers drive replay-buffer samplers; loss weights are
buffers of the :class:`~torchrl.objectives.LossModule`, updated in place here
so that ``state_dict`` and checkpoints carry their current value.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

__all__ = ["CoefficientScheduler", "linear_schedule"]


def linear_schedule(start: float, end: float, num_steps: int) -> Callable[[int], float]:
    """``start`` to ``end`` linearly over ``num_steps`` calls, then constant.

    Examples:
        >>> f = linear_schedule(0.0, 1.0, 4)
        >>> [f(i) for i in (0, 2, 4, 10)]
        [0.0, 0.5, 1.0, 1.0]
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    return lambda step: start + (end - start) * min(step, num_steps) / num_steps


class CoefficientScheduler:
    """Set a loss buffer (``lambda_vis``, ``lambda_act``, ...) to ``schedule(step)`` on every :meth:`step`.

    Examples:
        >>> from nowwam.modules import NowWAM
        >>> from nowwam.objectives import NowWAMLoss
        >>> loss = NowWAMLoss(NowWAM.tiny())
        >>> sched = CoefficientScheduler(loss, "lambda_vis", linear_schedule(0.0, 0.5, 2))
        >>> float(loss.lambda_vis)
        0.0
        >>> sched.step(); float(loss.lambda_vis)
        0.25
    """

    def __init__(self, loss: nn.Module, name: str, schedule: Callable[[int], float]) -> None:
        buf = getattr(loss, name, None)
        if not isinstance(buf, torch.Tensor) or name not in dict(loss.named_buffers()):
            raise AttributeError(f"{type(loss).__name__} has no coefficient buffer {name!r}.")
        self.loss, self.name, self.schedule = loss, name, schedule
        self.step_count = 0
        self._apply()

    def _apply(self) -> None:
        getattr(self.loss, self.name).fill_(float(self.schedule(self.step_count)))

    def step(self) -> None:
        self.step_count += 1
        self._apply()

    def state_dict(self) -> dict:
        return {"step_count": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.step_count = int(state["step_count"])
        self._apply()
