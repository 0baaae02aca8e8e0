"""Inference precision of a NowWAM model: fp32, bf16, or bf16 with an fp32 residual stream and softmax.

The authors' scored inference path (``nowwam/policy.py`` and ``nowwam/klein.py``
of github.com/xmz111/NowWAM) casts the MoT, the VAE and the proprio projection
to bf16 and, with their ``jax_fp32_residual`` / ``jax_naive_attention`` flags,
keeps the token streams in fp32 (the MoT's inputs are ``.float()``-ed and the
blocks run under ``torch.autocast(bfloat16)``, so every linear layer computes in
bf16 while the residual additions stay fp32) and computes the attention
scores and softmax in fp32. :data:`PRECISIONS` names the three modes:

* ``"fp32"``: weights and activations in fp32 (the default; what CPU runs use);
* ``"bf16"``: weights and inputs cast to bf16, everything computed in bf16;
* ``"bf16_fp32_residual"``: bf16 weights, fp32 residual streams (the output of
  every stream's entry projection is cast to fp32), bf16 matmuls under
  autocast, attention scores and softmax in fp32 (:func:`attention`).

Examples:
    >>> import torch
    >>> q = k = v = torch.randn(1, 2, 3, 4)  # [B, H, S, D]
    >>> mask = torch.ones(1, 1, 1, 3, dtype=torch.bool)
    >>> with fp32_softmax():
    ...     out = attention(q.bfloat16(), k.bfloat16(), v.bfloat16(), mask)
    >>> out.dtype, fp32_softmax_enabled()
    (torch.bfloat16, False)
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PRECISIONS", "attention", "fp32_softmax", "fp32_softmax_enabled", "residual_entry_modules",
           "run_precision", "cast_model", "check_precision"]

#: the inference precisions a :class:`~nowwam.modules.policy.NowWAMActor` offers
PRECISIONS = ("fp32", "bf16", "bf16_fp32_residual")

# a plain module global, not a ContextVar: torch.compile (fullgraph) traces a global read and guards on it,
# it cannot trace ContextVar.get; set only by the fp32_softmax context manager
_FP32_SOFTMAX = False
#: module names (last path component) whose output starts a residual stream: FLUX.2's image/text
#: embedders, Z-Image's caption embedder and patch embedder (``all_x_embedder.<key>``), the experts' input
_ENTRY_NAMES = ("x_embedder", "context_embedder", "cap_embedder", "action_in", "action_encoder")


def check_precision(precision: str, where: str = "precision") -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming the choices.

    Examples:
        >>> check_precision("bf16")
        'bf16'
    """
    if precision not in PRECISIONS:
        raise ValueError(f"{where} must be one of {PRECISIONS}, got {precision!r}.")
    return precision


def fp32_softmax_enabled() -> bool:
    """Whether :func:`attention` computes scores and softmax in fp32 (inside :func:`fp32_softmax`)."""
    return _FP32_SOFTMAX


@contextlib.contextmanager
def fp32_softmax(enabled: bool = True) -> Iterator[None]:
    """Within the block, :func:`attention` (backbone and expert) runs its softmax in fp32."""
    global _FP32_SOFTMAX
    previous, _FP32_SOFTMAX = _FP32_SOFTMAX, bool(enabled)
    try:
        yield
    finally:
        _FP32_SOFTMAX = previous


def attention(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
              mask: torch.Tensor | None = None) -> torch.Tensor:
    """Scaled dot-product attention on ``[B, H, S, D]`` tensors, ``mask`` bool (True = attend).

    Outside :func:`fp32_softmax` this is :func:`torch.nn.functional.scaled_dot_product_attention`.
    Inside it, the scores ``q k^T / sqrt(D)`` and their softmax are computed in
    fp32 with autocast off (masked scores set to the fp32 minimum, as the
    authors' explicit attention), and the probabilities are cast back to
    ``value``'s dtype for the product with ``value``.
    """
    if not _FP32_SOFTMAX:
        return F.scaled_dot_product_attention(query, key, value, attn_mask=mask)
    with torch.autocast(device_type=query.device.type, enabled=False):
        scores = torch.matmul(query.float(), key.float().transpose(-2, -1)) * query.shape[-1] ** -0.5
        if mask is not None:
            scores = scores.masked_fill(~mask.bool(), torch.finfo(scores.dtype).min)
        probs = torch.softmax(scores, dim=-1)
        return torch.matmul(probs.to(value.dtype), value)


def residual_entry_modules(model: nn.Module) -> list[nn.Module]:
    """The modules whose outputs start a residual stream (embedders of image, text, state and actions).

    Examples:
        >>> from nowwam.modules.model import NowWAM
        >>> sorted(type(m).__name__ for m in residual_entry_modules(NowWAM.tiny()))
        ['Linear', 'Linear', 'Linear']
    """
    out = []
    for name, module in model.named_modules():
        parts = name.split(".")
        if parts[-1] in _ENTRY_NAMES or (len(parts) >= 2 and parts[-2] == "all_x_embedder"):
            out.append(module)
    return out


def _to_fp32(_module, _inputs, output):
    return output.float() if torch.is_tensor(output) and output.is_floating_point() else output


def cast_model(model: nn.Module, precision: str) -> nn.Module:
    """Cast ``model``'s weights for ``precision`` in place (bf16 for both bf16 modes) and return it."""
    check_precision(precision)
    return model if precision == "fp32" else model.to(torch.bfloat16)


@contextlib.contextmanager
def run_precision(model: nn.Module, precision: str, device_type: str = "cpu") -> Iterator[None]:
    """The context of one forward in ``precision`` (the weights already cast by :func:`cast_model`).

    ``"bf16_fp32_residual"``: the entry projections' outputs become fp32 (forward
    hooks, removed on exit), the block runs under ``torch.autocast(device_type,
    bfloat16)`` and :func:`attention` in fp32 softmax. The other modes add nothing.
    """
    check_precision(precision)
    if precision != "bf16_fp32_residual":
        yield
        return
    handles = [m.register_forward_hook(_to_fp32) for m in residual_entry_modules(model)]
    try:
        with torch.autocast(device_type=device_type, dtype=torch.bfloat16), fp32_softmax():
            yield
    finally:
        for handle in handles:
            handle.remove()
