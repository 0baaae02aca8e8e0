"""The action expert: a separate DiT whose tokens read the backbone layer by layer.

Mixture-of-transformers attention: at layer ``i`` the action tokens' queries
attend to ``[backbone layer i keys/values (text padding masked) ; their own
keys/values]``. The backbone never attends to actions, so this two-pass
computation is exactly one joint masked attention over ``[text | image |
action]`` -- but the backbone runs once and its keys/values can be reused for
every action-denoising step.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import TimestepEmbedding, Timesteps, apply_rotary_emb
from torch import nn

from nowwam.modules.precision import attention

__all__ = ["ATTENTION_OBSERVERS", "ActionExpertConfig", "ActionExpert", "ActionExpertBlock", "check_expert_inputs",
           "mixed_attention"]

#: Callables ``observe(query, key, mask)`` shown the inputs of every :func:`mixed_attention` call
#: (``query`` ``[B, S_act, H, D]``, ``key`` ``[B, S_ctx + S_act, H, D]``, ``mask`` ``bool [B, 1, 1, S_k]``).
#: Empty by default, so SDPA stays the only work; :mod:`nowwam.viz.attention` fills it while recording maps.
ATTENTION_OBSERVERS: list = []


def mixed_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    context_key: torch.Tensor,
    context_value: torch.Tensor,
    context_mask: torch.Tensor,
) -> torch.Tensor:
    """Action queries over ``[context ; actions]``; all tensors ``[B, S, H, D]``.

    Args:
        query, key, value: the action tokens' projections.
        context_key, context_value: one backbone layer's recorded keys/values.
        context_mask: ``bool [B, S_ctx]``, False for padded text tokens.

    Returns:
        ``[B, S_act, H, D]`` attention output.
    """
    k = torch.cat([context_key.to(key.dtype), key], dim=1)
    v = torch.cat([context_value.to(value.dtype), value], dim=1)
    own = torch.ones(key.shape[:2], dtype=torch.bool, device=key.device)
    mask = torch.cat([context_mask, own], dim=1)[:, None, None, :]
    for observe in ATTENTION_OBSERVERS:  # empty unless attention maps are being recorded
        observe(query, k, mask)
    # SDPA, or fp32 scores/softmax inside nowwam.modules.precision.fp32_softmax
    out = attention(query.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), mask)
    return out.transpose(1, 2)


@dataclass
class ActionExpertConfig:
    """Shape of the action DiT.

    ``num_layers``, ``num_heads`` and ``head_dim`` must match the (pruned)
    backbone; ``width`` is the expert's own (authors: 1024 for FLUX.2-klein,
    1280 for Z-Image).
    """

    num_layers: int
    num_heads: int
    head_dim: int
    width: int = 1024
    action_dim: int = 7
    chunk_size: int = 16
    mlp_ratio: float = 4.0
    eps: float = 1e-6

    @classmethod
    def for_backbone(cls, backbone, **kwargs) -> "ActionExpertConfig":
        """Depth- and head-matched config for a :class:`GenerativeBackbone`."""
        return cls(num_layers=backbone.num_layers, num_heads=backbone.num_heads, head_dim=backbone.head_dim, **kwargs)


class ActionExpertBlock(nn.Module):
    """adaLN-modulated pre-norm block: mixed attention, then an MLP."""

    def __init__(self, cfg: ActionExpertConfig) -> None:
        super().__init__()
        inner = cfg.num_heads * cfg.head_dim
        self.head_dim = cfg.head_dim
        self.norm1 = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.norm2 = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.to_q = nn.Linear(cfg.width, inner, bias=False)
        self.to_k = nn.Linear(cfg.width, inner, bias=False)
        self.to_v = nn.Linear(cfg.width, inner, bias=False)
        # QK-norm as in the backbone so action logits live on the same scale as the context's
        self.norm_q = nn.RMSNorm(cfg.head_dim, eps=cfg.eps)
        self.norm_k = nn.RMSNorm(cfg.head_dim, eps=cfg.eps)
        self.to_out = nn.Linear(inner, cfg.width, bias=False)
        hidden = int(cfg.width * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(cfg.width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, cfg.width))
        self.modulation = nn.Linear(cfg.width, 6 * cfg.width)
        # adaLN-zero: each block starts as the identity
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def qkv(self, x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor, rope) -> tuple[torch.Tensor, ...]:
        """Normalised, modulated, RoPE'd action projections ``[B, T, H, D]``."""
        h = self.norm1(x) * (1 + scale) + shift
        q = self.norm_q(self.to_q(h).unflatten(-1, (-1, self.head_dim)))
        k = self.norm_k(self.to_k(h).unflatten(-1, (-1, self.head_dim)))
        v = self.to_v(h).unflatten(-1, (-1, self.head_dim))
        if rope is not None:
            q = apply_rotary_emb(q, rope, sequence_dim=1)
            k = apply_rotary_emb(k, rope, sequence_dim=1)
        return q, k, v

    def forward(self, x, temb, context_key, context_value, context_mask, rope) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(F.silu(temb))[:, None].chunk(6, dim=-1)
        q, k, v = self.qkv(x, shift1, scale1, rope)
        attn = mixed_attention(q, k, v, context_key, context_value, context_mask)
        x = x + gate1 * self.to_out(attn.flatten(2))
        x = x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)
        return x


def check_expert_inputs(expert: nn.Module, actions: torch.Tensor, action_time: torch.Tensor,
                        context: list, num_layers: int) -> None:
    """The input contract every action expert shares: ``[B, T, action_dim]`` actions, ``[B]`` times, one
    ``(k, v)`` context per expert layer (the expert is depth-matched to the pruned backbone).

    Examples:
        >>> from types import SimpleNamespace
        >>> expert = SimpleNamespace(cfg=SimpleNamespace(action_dim=7))
        >>> check_expert_inputs(expert, torch.zeros(2, 16, 7), torch.zeros(2), [None] * 3, 3)
        >>> check_expert_inputs(expert, torch.zeros(2, 16, 7), torch.zeros(2), [None] * 2, 3)
        Traceback (most recent call last):
        ...
        ValueError: SimpleNamespace has 3 layers but got context for 2 backbone layers; the expert must be depth-matched to the (pruned) backbone.
    """
    name = type(expert).__name__
    b, _, a = actions.shape
    if a != expert.cfg.action_dim:
        raise ValueError(f"{name}: actions last dim {a} != action_dim {expert.cfg.action_dim}.")
    if len(context) != num_layers:
        raise ValueError(f"{name} has {num_layers} layers but got context for {len(context)} backbone layers; "
                         "the expert must be depth-matched to the (pruned) backbone.")
    if action_time.shape != (b,):
        raise ValueError(f"{name}: action_time must be [{b}], got {tuple(action_time.shape)}.")


class ActionExpert(nn.Module):
    """Action DiT paired 1:1 with the backbone's attention layers.

    Args:
        cfg: the expert's shape.

    Examples:
        >>> import torch
        >>> cfg = ActionExpertConfig(num_layers=2, num_heads=2, head_dim=8, width=32, action_dim=7, chunk_size=4)
        >>> expert = ActionExpert(cfg)
        >>> ctx = [(torch.randn(3, 5, 2, 8), torch.randn(3, 5, 2, 8))] * 2
        >>> out = expert(torch.randn(3, 4, 7), torch.rand(3), ctx, torch.ones(3, 5, dtype=torch.bool))
        >>> out.shape
        torch.Size([3, 4, 7])
    """

    def __init__(self, cfg: ActionExpertConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_in = nn.Linear(cfg.action_dim, cfg.width)
        self.time_proj = Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(256, cfg.width)
        self.blocks = nn.ModuleList([ActionExpertBlock(cfg) for _ in range(cfg.num_layers)])
        self.norm_out = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.out_modulation = nn.Linear(cfg.width, 2 * cfg.width)
        self.action_out = nn.Linear(cfg.width, cfg.action_dim)
        nn.init.zeros_(self.out_modulation.weight)
        nn.init.zeros_(self.out_modulation.bias)

    def embed_time(self, t: torch.Tensor) -> torch.Tensor:
        """Action-time embedding; ``t`` in ``[0, 1]`` scaled like the backbone's (x1000)."""
        proj = self.time_proj(t.float() * 1000.0).to(self.action_in.weight.dtype)
        return self.time_embed(proj)

    def forward(
        self,
        actions: torch.Tensor,
        action_time: torch.Tensor,
        context: list[tuple[torch.Tensor, torch.Tensor]],
        context_mask: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Predict from noisy actions ``[B, T, A]`` at time ``[B]`` given per-layer context.

        Returns ``[B, T, A]``: the clean chunk for the regression head, the
        velocity ``noise - actions`` for the flow head (the heads decide).
        """
        check_expert_inputs(self, actions, action_time, context, len(self.blocks))
        x = self.action_in(actions.to(self.action_in.weight.dtype))
        temb = self.embed_time(action_time)
        for block, (k, v) in zip(self.blocks, context):
            x = block(x, temb, k, v, context_mask, rope)
        shift, scale = self.out_modulation(F.silu(temb))[:, None].chunk(2, dim=-1)
        return self.action_out(self.norm_out(x) * (1 + scale) + shift)
