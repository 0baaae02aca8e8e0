"""Masked proprio state: the padded dims of a mixed-embodiment batch reach the model as zeros.

``pad_state_dim`` (:func:`nowwam.data.load_datasets`) pads every dataset's state to one size and
writes which dims are real at :data:`~nowwam.keys.STATE_DIM_MASK_KEY`. After normalisation a
padded dim is not zero in general: the statistics of that dim come from the datasets where it is
real, so a 6-dim arm's zero padding becomes ``-mean / std`` of the 26-dim robot's joint. The loss
and the actor multiply the normalised state by the mask, so the model never sees those values.
"""
from __future__ import annotations

import torch

__all__ = ["mask_state"]


def mask_state(state: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``state`` with the dims where ``mask`` is False set to 0 (``mask=None``: unchanged).

    Args:
        state: ``[*B, S]`` normalised proprio state.
        mask: ``bool [*B, S]`` or ``[S]``, True for real dims; None when the batch has no mask.

    Examples:
        >>> mask_state(torch.tensor([[0.5, -1.5, 3.0]]), torch.tensor([[True, True, False]])).tolist()
        [[0.5, -1.5, 0.0]]
        >>> mask_state(torch.ones(2), None).tolist()
        [1.0, 1.0]
    """
    if mask is None:
        return state
    if mask.dtype != torch.bool:
        raise TypeError(f"state_dim_is_valid must be a bool mask, got dtype {mask.dtype}")
    if mask.shape[-1] != state.shape[-1] or (mask.ndim > 1 and mask.shape != state.shape):
        raise ValueError(f"state_dim_is_valid of shape {tuple(mask.shape)} does not fit the state of shape "
                         f"{tuple(state.shape)}")
    return state * mask.to(state.dtype)
