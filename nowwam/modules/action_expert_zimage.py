"""The authors' Z-Image action expert: Z-Image's own block design at the expert's width.

The authors' public Z-Image inference code (``nowwam/zimage.py`` of
github.com/xmz111/NowWAM, ``ZImageActionExpert`` / ``ZImageActionBlock``) fixes
the architecture; this module follows its description:

* one block per backbone layer, each a copy of a Z-Image transformer block:
  scale-only modulation (``adaLN_modulation``: width -> 4 x width, with bias,
  giving ``scale_msa, gate_msa, scale_mlp, gate_mlp`` in that order), tanh
  gates, sandwich RMSNorms around attention and feed-forward
  (``attention_norm1/2``, ``ffn_norm1/2``), RMSNorm on q and k per head, a
  SwiGLU feed-forward ``w2(silu(w1 x) * w3 x)`` of 4 x width;
* q, k, v project width -> the backbone's heads x head_dim (30 x 128 = 3840
  for Z-Image-6B, whose expert is 1280 wide), so the action tokens join the
  backbone's attention head for head;
* the time embedding is Z-Image's ``TimestepEmbedder`` (width, mid size width)
  of ``t x 1000``; it modulates every block and is *added to the action
  tokens* after the action encoder;
* the head: a LayerNorm without affine, ``SiLU -> Linear(width, 2 x width)``
  giving ``(shift, scale)``, then a linear layer to the action dim.

Their public code holds no Z-Image initialiser from the backbone (their
``training/prepare.py`` resizes FLUX.2-klein tensors only), so every tensor
here starts from the PyTorch default init; ``expert_init="backbone"`` is refused.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import apply_rotary_emb
from diffusers.models.normalization import RMSNorm
from diffusers.models.transformers.transformer_z_image import TimestepEmbedder
from torch import nn

from nowwam.modules.action_expert import check_expert_inputs, mixed_attention

__all__ = ["ZImageExpertConfig", "ZImageExpertBlock", "ZImageActionExpert"]


@dataclass
class ZImageExpertConfig:
    """Shape of the Z-Image-style expert (``num_layers``, ``num_heads``, ``head_dim`` from the backbone)."""

    num_layers: int
    num_heads: int
    head_dim: int
    width: int = 1280
    action_dim: int = 7
    chunk_size: int = 16
    ffn_mult: int = 4
    eps: float = 1e-5

    @classmethod
    def for_backbone(cls, backbone, width: int = 1280, **kwargs) -> "ZImageExpertConfig":
        """Depth, heads and head size of a :class:`~nowwam.modules.backbones.ZImageBackbone`."""
        if getattr(backbone, "family", None) != "zimage":
            raise ValueError(f"expert_style='zimage' copies Z-Image's blocks; the backbone is "
                             f"{getattr(backbone, 'family', type(backbone).__name__)!r}.")
        eps = float(backbone.transformer.config.norm_eps)
        return cls(num_layers=backbone.num_layers, num_heads=backbone.num_heads, head_dim=backbone.head_dim,
                   width=width, eps=eps, **kwargs)


class ZImageExpertBlock(nn.Module):
    """One Z-Image transformer block at the expert's width, attending over ``[context ; actions]``."""

    def __init__(self, cfg: ZImageExpertConfig) -> None:
        super().__init__()
        w, inner, eps = cfg.width, cfg.num_heads * cfg.head_dim, cfg.eps
        self.head_dim = cfg.head_dim
        self.adaLN_modulation = nn.Linear(w, 4 * w)
        self.to_q = nn.Linear(w, inner, bias=False)
        self.to_k = nn.Linear(w, inner, bias=False)
        self.to_v = nn.Linear(w, inner, bias=False)
        self.to_out = nn.Linear(inner, w, bias=False)
        self.norm_q = RMSNorm(cfg.head_dim, eps=eps)
        self.norm_k = RMSNorm(cfg.head_dim, eps=eps)
        self.attention_norm1 = RMSNorm(w, eps=eps)
        self.attention_norm2 = RMSNorm(w, eps=eps)
        self.ffn_norm1 = RMSNorm(w, eps=eps)
        self.ffn_norm2 = RMSNorm(w, eps=eps)
        self.w1 = nn.Linear(w, cfg.ffn_mult * w, bias=False)
        self.w2 = nn.Linear(cfg.ffn_mult * w, w, bias=False)
        self.w3 = nn.Linear(w, cfg.ffn_mult * w, bias=False)

    def forward(self, x, vec, context_key, context_value, context_mask, rope) -> torch.Tensor:
        scale_msa, gate_msa, scale_mlp, gate_mlp = self.adaLN_modulation(vec)[:, None].chunk(4, dim=-1)
        xn = self.attention_norm1(x) * (1 + scale_msa)
        q, k, v = (proj(xn).unflatten(-1, (-1, self.head_dim)) for proj in (self.to_q, self.to_k, self.to_v))
        q, k = self.norm_q(q), self.norm_k(k)
        if rope is not None:
            q = apply_rotary_emb(q, rope, sequence_dim=1)
            k = apply_rotary_emb(k, rope, sequence_dim=1)
        attn = mixed_attention(q, k, v, context_key, context_value, context_mask).flatten(2)
        x = x + gate_msa.tanh() * self.attention_norm2(self.to_out(attn))
        xn = self.ffn_norm1(x) * (1 + scale_mlp)
        return x + gate_mlp.tanh() * self.ffn_norm2(self.w2(F.silu(self.w1(xn)) * self.w3(xn)))


class ZImageActionExpert(nn.Module):
    """Action tokens through Z-Image-style blocks, one per backbone layer (same contract as :class:`ActionExpert`).

    Examples:
        >>> cfg = ZImageExpertConfig(num_layers=2, num_heads=2, head_dim=8, width=32, chunk_size=4)
        >>> expert = ZImageActionExpert(cfg)
        >>> ctx = [(torch.randn(3, 5, 2, 8), torch.randn(3, 5, 2, 8))] * 2
        >>> expert(torch.randn(3, 4, 7), torch.rand(3), ctx, torch.ones(3, 5, dtype=torch.bool)).shape
        torch.Size([3, 4, 7])
    """

    def __init__(self, cfg: ZImageExpertConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.action_encoder = nn.Linear(cfg.action_dim, w)
        self.time_embedder = TimestepEmbedder(w, mid_size=w)
        self.blocks = nn.ModuleList([ZImageExpertBlock(cfg) for _ in range(cfg.num_layers)])
        self.head_norm = nn.LayerNorm(w, eps=cfg.eps, elementwise_affine=False)
        self.head_modulation = nn.Sequential(nn.SiLU(), nn.Linear(w, 2 * w))
        self.head = nn.Linear(w, cfg.action_dim)

    def embed_time(self, t: torch.Tensor) -> torch.Tensor:
        """Z-Image's timestep embedding of ``t x 1000`` (``t`` in ``[0, 1]``), in the expert's dtype."""
        return self.time_embedder(t.float() * 1000.0).to(self.action_encoder.weight.dtype)

    def forward(
        self,
        actions: torch.Tensor,
        action_time: torch.Tensor,
        context: list[tuple[torch.Tensor, torch.Tensor]],
        context_mask: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Same contract as :meth:`nowwam.modules.ActionExpert.forward`."""
        check_expert_inputs(self, actions, action_time, context, self.cfg.num_layers)
        vec = self.embed_time(action_time)
        x = self.action_encoder(actions.to(self.action_encoder.weight.dtype))
        x = x + vec[:, None].to(x.dtype)  # the time embedding joins the action tokens, as in the authors' pre_dit
        for block, (k, v) in zip(self.blocks, context):
            x = block(x, vec, k, v, context_mask, rope)
        shift, scale = self.head_modulation(vec)[:, None].chunk(2, dim=-1)
        return self.head(self.head_norm(x) * (1 + scale) + shift)
