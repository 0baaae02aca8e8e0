"""Loss reductions shared by NowWAM objectives (pure functions)."""
from __future__ import annotations

import torch

__all__ = ["masked_action_mse", "per_sample_mse"]


def masked_action_mse(
    prediction: torch.Tensor,
    target: torch.Tensor,
    is_pad: torch.Tensor | None = None,
    dim_is_valid: torch.Tensor | None = None,
    sample_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """MSE over an action chunk that ignores padded steps and invalid dims.

    Mean over valid dims per step, then over valid steps per sample, then over
    the samples that have at least one valid step (a sample with none adds
    nothing, rather than a NaN).

    Args:
        prediction, target: ``[B, T, A]``.
        is_pad: ``bool [B, T]``, True for padded steps.
        dim_is_valid: ``bool [A]`` or ``[B, A]``, True for dims that count.
        sample_weight: ``[B]`` per-sample weights (e.g. a function of the
            flow time); the result is then the weighted mean over samples,
            ``sum(w * mse) / n`` with ``n`` the samples that count, so weights
            of mean 1 keep the loss's scale.

    Examples:
        >>> p, y = torch.zeros(1, 2, 2), torch.tensor([[[1., 3.], [5., 5.]]])
        >>> masked_action_mse(p, y).item()  # ((1+9)/2 + 25) / 2
        15.0
        >>> masked_action_mse(p, y, is_pad=torch.tensor([[False, True]])).item()
        5.0
        >>> masked_action_mse(p, y, dim_is_valid=torch.tensor([True, False])).item()
        13.0
        >>> masked_action_mse(p, y, sample_weight=torch.tensor([2.0])).item()
        30.0
    """
    if prediction.shape != target.shape or prediction.ndim != 3:
        raise ValueError(
            f"masked_action_mse: prediction {tuple(prediction.shape)} and target {tuple(target.shape)} "
            "must both be [B, T, A]."
        )
    b, t, a = target.shape
    err = (prediction - target.to(prediction.dtype)).pow(2)
    dims = torch.ones(b, a, dtype=err.dtype, device=err.device)
    if dim_is_valid is not None:
        if dim_is_valid.dtype != torch.bool or dim_is_valid.shape[-1] != a or dim_is_valid.ndim > 2:
            raise ValueError(
                f"masked_action_mse: dim_is_valid must be bool [A={a}] or [B, A], got "
                f"{dim_is_valid.dtype} {tuple(dim_is_valid.shape)}."
            )
        dims = dims * dim_is_valid.to(err.dtype).expand(b, a)
    steps = torch.ones(b, t, dtype=err.dtype, device=err.device)
    if is_pad is not None:
        if is_pad.dtype != torch.bool or is_pad.shape != (b, t):
            raise ValueError(
                f"masked_action_mse: is_pad must be bool [B={b}, T={t}], got {is_pad.dtype} {tuple(is_pad.shape)}."
            )
        steps = steps * (~is_pad).to(err.dtype)
    per_step = (err * dims[:, None, :]).sum(-1) / dims.sum(-1, keepdim=True).clamp(min=1)
    n_steps = steps.sum(-1)
    per_sample = (per_step * steps).sum(-1) / n_steps.clamp(min=1)
    has_valid = (n_steps > 0) & (dims.sum(-1) > 0)
    if sample_weight is not None:
        if sample_weight.shape != (b,):
            raise ValueError(f"masked_action_mse: sample_weight must be [B={b}], got {tuple(sample_weight.shape)}.")
        per_sample = per_sample * sample_weight.to(per_sample.dtype)
    return (per_sample * has_valid).sum() / has_valid.sum().clamp(min=1)


def per_sample_mse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error per sample ``[B]`` (mean over all non-batch dims)."""
    return (prediction - target.to(prediction.dtype)).pow(2).flatten(1).mean(-1)
