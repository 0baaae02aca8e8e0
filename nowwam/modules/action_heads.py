"""How the action expert is trained and sampled: regression or flow matching.

A head turns a clean action chunk into the expert's training input, time and
target, and turns an expert into a sampler. Both are stateless apart from
their hyper-parameters.
"""
from __future__ import annotations

from typing import Callable

import torch

from nowwam.modules.flow import euler_sigmas, interpolate, sample_sigma, velocity_target

__all__ = ["ActionHead", "RegressionHead", "FlowMatchingHead", "make_action_head"]

#: ``predict(actions_in [B,T,A], action_time [B]) -> [B,T,A]``
Predictor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _randn(shape, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    if generator is None:
        return torch.randn(shape, device=like.device, dtype=like.dtype)
    return torch.randn(shape, generator=generator, device=generator.device, dtype=like.dtype).to(like.device)


class ActionHead:
    """Interface: :meth:`training_example` and :meth:`sample`."""

    name: str = "base"
    num_steps: int = 1

    def training_example(self, actions: torch.Tensor, generator: torch.Generator | None = None):
        """Return ``(expert_input, action_time, target)`` for a clean chunk ``[B, T, A]``."""
        raise NotImplementedError

    def sample(self, predict: Predictor, like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw a chunk shaped like ``like`` ``[B, T, A]`` by calling ``predict``."""
        raise NotImplementedError


class RegressionHead(ActionHead):
    """Pure noise in at action-time 1, the clean chunk out (authors' LIBERO setting).

    Examples:
        >>> head = RegressionHead()
        >>> x, t, y = head.training_example(torch.ones(2, 4, 3))
        >>> t.tolist(), bool((y == 1).all())
        ([1.0, 1.0], True)
    """

    name = "regression"

    def training_example(self, actions, generator=None):
        b = actions.shape[0]
        noise = _randn(actions.shape, actions, generator)
        return noise, torch.ones(b, device=actions.device, dtype=actions.dtype), actions

    def sample(self, predict, like, generator=None):
        noise = _randn(like.shape, like, generator)
        return predict(noise, torch.ones(like.shape[0], device=like.device, dtype=like.dtype))


class FlowMatchingHead(ActionHead):
    """Rectified flow on the chunk: shifted action-time, ``K`` Euler steps at inference.

    The authors' RoboCasa setting is ``num_steps=4, shift=5``.

    Examples:
        >>> head = FlowMatchingHead(num_steps=4, shift=5.0)
        >>> x, t, v = head.training_example(torch.zeros(2, 4, 3), torch.Generator().manual_seed(0))
        >>> torch.allclose(v, x / t[:, None, None])  # x_t = t*eps for a zero chunk
        True
        >>> head.sample(lambda a, t: torch.zeros_like(a), torch.zeros(1, 4, 3)).shape
        torch.Size([1, 4, 3])
    """

    name = "flow"

    def __init__(self, num_steps: int = 4, shift: float = 5.0) -> None:
        if num_steps < 1:
            raise ValueError(f"FlowMatchingHead: num_steps must be >= 1, got {num_steps}.")
        if shift <= 0:
            raise ValueError(f"FlowMatchingHead: shift must be > 0, got {shift}.")
        self.num_steps = int(num_steps)
        self.shift = float(shift)

    def training_example(self, actions, generator=None):
        t = sample_sigma((actions.shape[0],), self.shift, generator=generator, device=actions.device, dtype=actions.dtype)
        noise = _randn(actions.shape, actions, generator)
        return interpolate(actions, noise, t), t, velocity_target(actions, noise)

    def sample(self, predict, like, generator=None):
        x = _randn(like.shape, like, generator)
        sigmas = euler_sigmas(self.num_steps, self.shift, device=like.device)
        for s, s_next in zip(sigmas[:-1], sigmas[1:]):
            t = torch.full((like.shape[0],), float(s), device=like.device, dtype=like.dtype)
            x = x + (s_next - s) * predict(x, t)  # dx/dsigma = noise - x0
        return x


def make_action_head(head: str | ActionHead, **kwargs) -> ActionHead:
    """``"regression"`` | ``"flow"`` | an :class:`ActionHead` instance."""
    if isinstance(head, ActionHead):
        return head
    if head == "regression":
        if kwargs:
            raise ValueError(f"RegressionHead takes no options, got {sorted(kwargs)}.")
        return RegressionHead()
    if head == "flow":
        return FlowMatchingHead(**kwargs)
    raise ValueError(f"unknown action head {head!r}; expected 'regression', 'flow' or an ActionHead.")
