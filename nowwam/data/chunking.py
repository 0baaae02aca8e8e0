"""Action chunks with episode-end padding, and the delta-action transform.

NowWAM regresses the next ``C`` (= 16) actions from every frame. The chunk of
frame ``t`` of an episode of length ``T`` is ``a[t], ..., a[t + C - 1]``;
steps past the episode end do not exist and are *padded*:

* ``pad="repeat"`` (default, as LeRobot and TorchRL's
  :class:`~torchrl.envs.transforms.ActionChunkTransform` do): the last action
  of the episode is repeated, so a policy that ignores the mask still sees a
  plausible "hold still" target;
* ``pad="zero"``: padded steps are zeros.

Either way ``action_is_pad`` (``bool [*, C]``, True = padded) marks them, and
the action loss excludes them. The readers compute the chunks once per
episode at conversion time (so a uniformly sampled frame never needs its
neighbours from storage).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY

__all__ = ["action_chunks", "DeltaActions"]

_PADS = ("repeat", "zero")


def action_chunks(actions: torch.Tensor, chunk_size: int, *, pad: str = "repeat") -> tuple[torch.Tensor, torch.Tensor]:
    """Future-action chunks of one episode.

    Args:
        actions: ``[T, A]`` actions of a single episode.
        chunk_size: ``C``, the number of future actions per frame.
        pad: ``"repeat"`` (last action) or ``"zero"`` for steps past the end.

    Returns:
        ``(chunk [T, C, A], is_pad bool [T, C])``.

    Examples:
        >>> a = torch.arange(3.0).unsqueeze(-1)          # a 3-step episode
        >>> chunk, is_pad = action_chunks(a, 4)
        >>> chunk[1].squeeze(-1).tolist(), is_pad[1].tolist()
        ([1.0, 2.0, 2.0, 2.0], [False, False, True, True])
        >>> action_chunks(a, 4, pad="zero")[0][2].squeeze(-1).tolist()
        [2.0, 0.0, 0.0, 0.0]
    """
    if pad not in _PADS:
        raise ValueError(f"action_chunks: pad must be one of {_PADS}, got {pad!r}.")
    if chunk_size < 1:
        raise ValueError(f"action_chunks: chunk_size must be >= 1, got {chunk_size}.")
    if actions.ndim != 2:
        raise ValueError(f"action_chunks: actions must be [T, A], got shape {tuple(actions.shape)}.")
    t = actions.shape[0]
    if t == 0:
        raise ValueError("action_chunks: empty episode (T = 0).")
    idx = torch.arange(t).unsqueeze(1) + torch.arange(chunk_size).unsqueeze(0)  # [T, C]
    is_pad = idx >= t
    chunk = actions[idx.clamp_max(t - 1)]
    if pad == "zero":
        chunk = chunk.masked_fill(is_pad.unsqueeze(-1), 0.0)
    return chunk, is_pad


class DeltaActions(Transform):
    """Express masked action dims relative to the current state, and back.

    ``forward`` (data side) computes ``chunk[..., d] -= state[..., d]`` for
    every dim ``d`` where ``mask`` is True, for all chunk steps; ``inv`` (the
    policy's output side) adds the state back. With ``mask`` covering the first
    6 dims this is the authors' "delta mask": absolute end-effector targets
    become offsets from the current pose while the gripper stays absolute. On
    LIBERO the stored actions are already deltas, so the mask is off by default
    in the training config; this transform is for absolute-action datasets.

    Statistics for :class:`~nowwam.data.normalize.BoundsNormalize` must be
    computed on the delta actions when this transform runs before it (see
    :func:`~nowwam.data.normalize.compute_min_max`).

    Args:
        mask: ``bool [A]`` or a sequence of bools; or an int ``k`` for "the
            first ``k`` dims". Its length must match the action dim at call time
            (an int mask adapts to any action dim).
        action_key: key of the chunk ``[*, C, A]`` (or a single action ``[*, A]``).
        state_key: key of the state ``[*, S]`` with ``S >= max masked dim + 1``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("vla_action", "chunk"): torch.ones(2, 4, 7),
        ...                  ("observation", "state"): torch.full((2, 8), 0.25)}, [2])
        >>> t = DeltaActions(6)
        >>> out = t(td.clone())
        >>> out["vla_action", "chunk"][0, 0].tolist()
        [0.75, 0.75, 0.75, 0.75, 0.75, 0.75, 1.0]
        >>> torch.equal(t.inv(out)["vla_action", "chunk"], td["vla_action", "chunk"])
        True
    """

    def __init__(
        self,
        mask: int | Sequence[bool] | torch.Tensor = 6,
        *,
        action_key: NestedKey = ACTION_CHUNK_KEY,
        state_key: NestedKey = STATE_KEY,
    ) -> None:
        super().__init__(in_keys=[action_key, state_key], out_keys=[action_key], in_keys_inv=[action_key], out_keys_inv=[action_key])
        if isinstance(mask, int):
            self.num_first = mask
            self.register_buffer("mask", torch.zeros(0, dtype=torch.bool))
        else:
            self.num_first = None
            self.register_buffer("mask", torch.as_tensor(mask, dtype=torch.bool))

    def _mask_for(self, action_dim: int) -> torch.Tensor:
        if self.num_first is not None:
            if self.num_first > action_dim:
                raise ValueError(f"DeltaActions: mask covers {self.num_first} dims but the action has {action_dim}.")
            m = torch.zeros(action_dim, dtype=torch.bool)
            m[: self.num_first] = True
            return m
        if self.mask.numel() != action_dim:
            raise ValueError(f"DeltaActions: mask has {self.mask.numel()} dims but the action has {action_dim}.")
        return self.mask

    def _apply(self, tensordict: TensorDictBase, sign: float) -> TensorDictBase:
        action_key, state_key = self.in_keys
        action = tensordict.get(action_key, None)
        state = tensordict.get(state_key, None)
        if action is None or state is None:
            raise KeyError(f"DeltaActions: needs {action_key!r} and {state_key!r}; batch has {sorted(map(str, tensordict.keys(True, True)))}.")
        mask = self._mask_for(action.shape[-1]).to(action.device)
        d = int(mask.nonzero().max()) + 1 if mask.any() else 0
        if state.shape[-1] < d:
            raise ValueError(f"DeltaActions: state {state_key!r} has {state.shape[-1]} dims, the mask needs {d}.")
        offset = torch.zeros(*state.shape[:-1], action.shape[-1], dtype=action.dtype, device=action.device)
        offset[..., mask] = state[..., :d][..., mask[:d]].to(action.dtype)
        if action.ndim == state.ndim + 1:  # a chunk: same offset for every step
            offset = offset.unsqueeze(-2)
        tensordict.set(action_key, action + sign * offset)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply(tensordict, -1.0)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply(next_tensordict, -1.0)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply(tensordict, 1.0)
