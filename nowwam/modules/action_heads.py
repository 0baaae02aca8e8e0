"""How the action expert is trained and sampled: regression or flow matching.

A head turns a clean action chunk into the expert's training input, time and
target, and turns an expert into a sampler. Both are stateless apart from
their hyper-parameters.
"""
from __future__ import annotations

from typing import Callable

import torch

from tensordict.utils import NestedKey

from nowwam.keys import ACTION_CHUNK_KEY
from nowwam.modules.flow import euler_sigmas
from nowwam.modules.noiser import FlowNoiser

__all__ = ["ACTION_HEADS", "ActionHead", "FLOW_LOSS_WEIGHTINGS", "RegressionHead", "FlowMatchingHead", "bell_weight", "make_action_head"]

#: ``FlowMatchingHead(loss_weighting=...)`` values
FLOW_LOSS_WEIGHTINGS = ("none", "bell")

#: ``predict(actions_in [B,T,A], action_time [B]) -> [B,T,A]``
Predictor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _randn(shape, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    if generator is None:
        return torch.randn(shape, device=like.device, dtype=like.dtype)
    return torch.randn(shape, generator=generator, device=generator.device, dtype=like.dtype).to(like.device)


class ActionHead:
    """Interface: :meth:`make_noiser`, :meth:`expert_target` and :meth:`sample`.

    Training noise for the actions is drawn by a :class:`FlowNoiser` (so it can
    also be drawn ahead of time, e.g. in a replay buffer or once per global
    batch); the head says how the expert's prediction is supervised.
    """

    name: str = "base"
    num_steps: int = 1

    def make_noiser(
        self, in_key: NestedKey = ACTION_CHUNK_KEY, namespace: NestedKey = "action_noiser", generator=None
    ) -> FlowNoiser:
        """The noiser that produces the expert's input (``noisy``) and time (``sigma``)."""
        raise NotImplementedError

    def expert_target(self, clean: torch.Tensor, noised: dict[str, torch.Tensor]) -> torch.Tensor:
        """What the expert's output is compared with."""
        raise NotImplementedError

    def training_example(self, actions: torch.Tensor, generator: torch.Generator | None = None):
        """Return ``(expert_input, action_time, target)`` for a clean chunk ``[B, T, A]``."""
        noised = self.make_noiser(generator=generator).noise_tensor(actions)
        return noised["noisy"], noised["sigma"], self.expert_target(actions, noised)

    def sample(self, predict: Predictor, like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw a chunk shaped like ``like`` ``[B, T, A]`` by calling ``predict``."""
        raise NotImplementedError

    def loss_weight(self, action_time: torch.Tensor) -> torch.Tensor | None:
        """Per-sample weights ``[B]`` of the action loss from the action time (``None``: unweighted)."""
        return None


def bell_weight(sigma: torch.Tensor, shift: float = 1.0, *, grid: int = 1000) -> torch.Tensor:
    """The authors' bell-shaped, mean-one flow-loss weight of the (shifted) flow time ``sigma``.

    As their RoboCasa scheduler (github xmz111/NowWAM,
    ``training/_core/models/backbones/schedulers/scheduler_continuous.py``,
    ``training_weight``): a bump over the timestep ``t = grid * sigma`` itself,
    ``y = exp(-2 ((t - grid/2) / grid)^2)``, minus its minimum and divided by
    its mean, both over their table of the training draw
    (``u = 1, 1 - 1/grid, ..., 1/grid`` through the time shift). It peaks at
    ``sigma = 0.5`` whatever the shift; ``shift`` only sets the table.

    Examples:
        >>> w = bell_weight(torch.tensor([0.0, 0.5, 1.0]), 5.0)
        >>> [round(x, 3) for x in w.tolist()]
        [0.0, 2.076, 0.0]
        >>> u = torch.linspace(0, 1, 100001)
        >>> round(bell_weight(5 * u / (1 + 4 * u), 5.0).mean().item(), 2)  # mean one over the shifted draw
        1.0
    """
    if shift <= 0:
        raise ValueError(f"bell_weight: shift must be > 0, got {shift}")
    table_u = torch.arange(grid, 0, -1, dtype=torch.float64) / grid
    table = shift * table_u / (1.0 + (shift - 1.0) * table_u)  # the shifted sigmas of their table
    bump = lambda s: torch.exp(-2.0 * (s - 0.5) ** 2)  # noqa: E731  ((t - grid/2) / grid = sigma - 1/2)
    floor = bump(table).min()
    mean = (bump(table) - floor).mean()
    return ((bump(sigma.clamp(0.0, 1.0).double()) - floor) / (mean + 1e-10)).to(sigma.dtype)


class RegressionHead(ActionHead):
    """Pure noise in at action-time 1, the clean chunk out (authors' LIBERO setting).

    Examples:
        >>> head = RegressionHead()
        >>> x, t, y = head.training_example(torch.ones(2, 4, 3))
        >>> t.tolist(), bool((y == 1).all())
        ([1.0, 1.0], True)
    """

    name = "regression"

    def make_noiser(self, in_key=ACTION_CHUNK_KEY, namespace="action_noiser", generator=None):
        return FlowNoiser(in_key, namespace, sigma=1.0, generator=generator)

    def expert_target(self, clean, noised):
        return clean

    def sample(self, predict, like, generator=None):
        noise = _randn(like.shape, like, generator)
        return predict(noise, torch.ones(like.shape[0], device=like.device, dtype=like.dtype))


class FlowMatchingHead(ActionHead):
    """Rectified flow on the chunk: shifted action-time, ``K`` Euler steps at inference.

    The authors' RoboCasa setting (github xmz111/NowWAM, ``training/robocasa.py``)
    is ``num_steps=4, shift=5`` with the per-sample action loss multiplied by
    their bell-shaped weight of the shifted time (``loss_weighting="bell"``,
    :func:`bell_weight`).

    Examples:
        >>> head = FlowMatchingHead(num_steps=4, shift=5.0)
        >>> x, t, v = head.training_example(torch.zeros(2, 4, 3), torch.Generator().manual_seed(0))
        >>> torch.allclose(v, x / t[:, None, None])  # x_t = t*eps for a zero chunk
        True
        >>> head.sample(lambda a, t: torch.zeros_like(a), torch.zeros(1, 4, 3)).shape
        torch.Size([1, 4, 3])
    """

    name = "flow"

    def __init__(self, num_steps: int = 4, shift: float = 5.0, loss_weighting: str = "none") -> None:
        if num_steps < 1:
            raise ValueError(f"FlowMatchingHead: num_steps must be >= 1, got {num_steps}.")
        if shift <= 0:
            raise ValueError(f"FlowMatchingHead: shift must be > 0, got {shift}.")
        if loss_weighting not in FLOW_LOSS_WEIGHTINGS:
            raise ValueError(f"FlowMatchingHead: loss_weighting must be one of {FLOW_LOSS_WEIGHTINGS}, got {loss_weighting!r}.")
        self.num_steps = int(num_steps)
        self.shift = float(shift)
        self.loss_weighting = loss_weighting

    def loss_weight(self, action_time):
        """``"bell"``: :func:`bell_weight` of the action time under this head's shift; ``"none"``: ``None``."""
        return bell_weight(action_time, self.shift) if self.loss_weighting == "bell" else None

    def make_noiser(self, in_key=ACTION_CHUNK_KEY, namespace="action_noiser", generator=None):
        return FlowNoiser(in_key, namespace, shift=self.shift, generator=generator)

    def expert_target(self, clean, noised):
        return noised["target"]

    def sample(self, predict, like, generator=None):
        x = _randn(like.shape, like, generator)
        sigmas = euler_sigmas(self.num_steps, self.shift, device=like.device)
        for s, s_next in zip(sigmas[:-1], sigmas[1:]):
            t = torch.full((like.shape[0],), float(s), device=like.device, dtype=like.dtype)
            x = x + (s_next - s) * predict(x, t)  # dx/dsigma = noise - x0
        return x


#: ``model.head`` values: one regressed chunk (LIBERO) or a flow-matching sampler over chunks (RoboCasa)
ACTION_HEADS = ("regression", "flow")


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
    raise ValueError(f"unknown action head {head!r}; expected one of {ACTION_HEADS} or an ActionHead.")
