"""The authors' action expert: the backbone's block types mirrored 1:1 at a smaller width.

For a FLUX.2 backbone with ``D`` double-stream and ``S`` single-stream blocks
the expert has ``D`` *double-style* blocks (fused qkv, QK RMSNorm, SwiGLU
MLP, no biases) followed by ``S`` *single-style* parallel blocks (one linear
for ``[qkv ; SwiGLU in]``, one linear out over ``[attention ; MLP]``), so
expert layer ``i`` is paired with backbone layer ``i`` of the same type. As in
FLUX.2, one adaLN modulation is shared by all double blocks (``6 x width``)
and one by all single blocks (``3 x width``), the time MLP has no biases and
the output is a LayerNorm with adaLN scale/shift and a linear head.

:meth:`MirroredActionExpert.init_from_backbone` initialises every tensor but
the action input and head from the backbone's corresponding tensor, linearly
interpolated from the backbone's width to the expert's (and the MLP's hidden
size likewise), multiplied by ``sqrt(backbone width / expert width)`` when an
input dimension was resized (the authors' rule, applied with that one factor
to every resized input dimension); the action input and head get a
fixed-seed uniform init.

At the authors' shape (klein-4B pruned to 5 + 10 blocks, width 1024, MLP
4096) this is about 390 M parameters. The attention width (heads x head dim)
is the backbone's: the action queries attend to the backbone's keys.

Z-Image: the authors' Z-Image expert is documented only as width 1280 with
30 x 128 heads; that is the generic :class:`~nowwam.modules.ActionExpert` at
``expert_width=1280``. The mirrored style needs a FLUX.2 backbone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import TimestepEmbedding, Timesteps, apply_rotary_emb
from torch import nn

from nowwam.modules.action_expert import mixed_attention

__all__ = ["MirroredExpertConfig", "MirroredActionExpert", "resize_dim", "EXPERT_STYLES"]

#: ``model.expert_style`` values: "generic" (ActionExpert), "mirrored" (FLUX.2's block types, this module),
#: "zimage" (Z-Image's block, :mod:`nowwam.modules.action_expert_zimage`)
EXPERT_STYLES = ("generic", "mirrored", "zimage")


def resize_dim(t: torch.Tensor, dim: int, size: int, chunks: int = 1, keep: int = 0) -> torch.Tensor:
    """Linearly interpolate ``t`` along ``dim`` to ``size`` (endpoints kept, ``align_corners=True``).

    ``keep`` leading entries are copied unchanged; the rest is split into
    ``chunks`` equal parts, each resized to ``size`` (e.g. the 6 parts of a
    modulation, or the gate/up halves of a SwiGLU projection).

    Examples:
        >>> resize_dim(torch.tensor([[0.0, 3.0, 6.0, 9.0]]), 1, 3).tolist()
        [[0.0, 4.5, 9.0]]
        >>> resize_dim(torch.arange(6.0), 0, 2, chunks=2, keep=2).tolist()
        [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    """
    head, rest = t.narrow(dim, 0, keep), t.narrow(dim, keep, t.shape[dim] - keep)
    parts = []
    for part in rest.chunk(chunks, dim=dim):
        x = part.movedim(dim, -1)
        shape = x.shape
        if shape[-1] == size:
            y = x
        else:
            y = F.interpolate(x.reshape(1, -1, shape[-1]).float(), size=size, mode="linear", align_corners=True)
            y = y.reshape(*shape[:-1], size).to(t.dtype)
        parts.append(y.movedim(-1, dim))
    return torch.cat([head, *parts], dim=dim)


@dataclass
class MirroredExpertConfig:
    """Shape of the mirrored expert; ``num_double`` / ``num_single`` / heads match the backbone."""

    num_double: int
    num_single: int
    num_heads: int
    head_dim: int
    width: int = 1024
    mlp_hidden: int = 4096
    time_channels: int = 256
    action_dim: int = 7
    chunk_size: int = 16
    eps: float = 1e-6

    @property
    def num_layers(self) -> int:
        return self.num_double + self.num_single

    @classmethod
    def for_backbone(cls, backbone, width: int = 1024, mlp_ratio: float = 4.0, **kwargs) -> "MirroredExpertConfig":
        """Block types, heads and time channels of a :class:`~nowwam.modules.backbones.Flux2Backbone`."""
        inner = getattr(backbone, "transformer", None)
        if getattr(backbone, "family", None) != "flux2" or inner is None:
            raise ValueError(
                f"expert_style='mirrored' mirrors FLUX.2's double/single blocks; got a {getattr(backbone, 'family', type(backbone).__name__)!r} "
                "backbone. For Z-Image use the generic expert (expert_style='generic', expert_width=1280) or the "
                "authors' Z-Image expert (expert_style='zimage')."
            )
        return cls(num_double=len(inner.transformer_blocks), num_single=len(inner.single_transformer_blocks),
                   num_heads=backbone.num_heads, head_dim=backbone.head_dim, width=width,
                   mlp_hidden=int(width * mlp_ratio), time_channels=inner.config.timestep_guidance_channels, **kwargs)


class _Attention(nn.Module):
    def __init__(self, cfg: MirroredExpertConfig) -> None:
        super().__init__()
        self.head_dim = cfg.head_dim
        self.norm_q = nn.RMSNorm(cfg.head_dim, eps=cfg.eps)
        self.norm_k = nn.RMSNorm(cfg.head_dim, eps=cfg.eps)

    def attend(self, qkv, rope, context_key, context_value, context_mask) -> torch.Tensor:
        q, k, v = (t.unflatten(-1, (-1, self.head_dim)) for t in qkv.chunk(3, dim=-1))
        q, k = self.norm_q(q), self.norm_k(k)
        if rope is not None:
            q = apply_rotary_emb(q, rope, sequence_dim=1)
            k = apply_rotary_emb(k, rope, sequence_dim=1)
        return mixed_attention(q, k, v, context_key, context_value, context_mask).flatten(2)


class MirroredDoubleBlock(_Attention):
    """Double-style block (image-stream half of a FLUX.2 double block)."""

    def __init__(self, cfg: MirroredExpertConfig) -> None:
        super().__init__(cfg)
        inner = cfg.num_heads * cfg.head_dim
        self.norm1 = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.norm2 = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.to_qkv = nn.Linear(cfg.width, 3 * inner, bias=False)
        self.to_out = nn.Linear(inner, cfg.width, bias=False)
        self.ff_in = nn.Linear(cfg.width, 2 * cfg.mlp_hidden, bias=False)
        self.ff_out = nn.Linear(cfg.mlp_hidden, cfg.width, bias=False)

    def forward(self, x, mod, context_key, context_value, context_mask, rope) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = mod
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + gate1 * self.to_out(self.attend(self.to_qkv(h), rope, context_key, context_value, context_mask))
        gate, up = self.ff_in(self.norm2(x) * (1 + scale2) + shift2).chunk(2, dim=-1)
        return x + gate2 * self.ff_out(F.silu(gate) * up)


class MirroredSingleBlock(_Attention):
    """Single-style parallel block: attention and SwiGLU MLP from one projection."""

    def __init__(self, cfg: MirroredExpertConfig) -> None:
        super().__init__(cfg)
        self.inner = cfg.num_heads * cfg.head_dim
        self.norm = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.to_qkv_mlp = nn.Linear(cfg.width, 3 * self.inner + 2 * cfg.mlp_hidden, bias=False)
        self.to_out = nn.Linear(self.inner + cfg.mlp_hidden, cfg.width, bias=False)

    def forward(self, x, mod, context_key, context_value, context_mask, rope) -> torch.Tensor:
        shift, scale, gate = mod
        proj = self.to_qkv_mlp(self.norm(x) * (1 + scale) + shift)
        qkv, mlp = proj.split([3 * self.inner, proj.shape[-1] - 3 * self.inner], dim=-1)
        attn = self.attend(qkv, rope, context_key, context_value, context_mask)
        g, up = mlp.chunk(2, dim=-1)
        return x + gate * self.to_out(torch.cat([attn, F.silu(g) * up], dim=-1))


class MirroredActionExpert(nn.Module):
    """The authors' action DiT (see the module docstring); same call as :class:`~nowwam.modules.ActionExpert`.

    Examples:
        >>> cfg = MirroredExpertConfig(num_double=1, num_single=2, num_heads=2, head_dim=8, width=16, mlp_hidden=32,
        ...                            time_channels=32, chunk_size=4)
        >>> expert = MirroredActionExpert(cfg)
        >>> ctx = [(torch.randn(3, 5, 2, 8), torch.randn(3, 5, 2, 8))] * 3
        >>> expert(torch.randn(3, 4, 7), torch.rand(3), ctx, torch.ones(3, 5, dtype=torch.bool)).shape
        torch.Size([3, 4, 7])
    """

    def __init__(self, cfg: MirroredExpertConfig, *, seed: int = 0) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_in = nn.Linear(cfg.action_dim, cfg.width)
        self.time_proj = Timesteps(cfg.time_channels, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(cfg.time_channels, cfg.width, sample_proj_bias=False)
        self.double_modulation = nn.Linear(cfg.width, 6 * cfg.width, bias=False)
        self.single_modulation = nn.Linear(cfg.width, 3 * cfg.width, bias=False)
        self.double_blocks = nn.ModuleList([MirroredDoubleBlock(cfg) for _ in range(cfg.num_double)])
        self.single_blocks = nn.ModuleList([MirroredSingleBlock(cfg) for _ in range(cfg.num_single)])
        self.norm_out = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=cfg.eps)
        self.out_modulation = nn.Linear(cfg.width, 2 * cfg.width, bias=False)  #: (scale, shift), as FLUX.2's norm_out
        self.action_out = nn.Linear(cfg.width, cfg.action_dim)
        if not self.action_in.weight.is_meta:
            # from scratch: adaLN-zero, every block starts as the identity
            for lin in (self.double_modulation, self.single_modulation, self.out_modulation):
                nn.init.zeros_(lin.weight)
            self.init_action_io(seed)

    @property
    def blocks(self) -> list[nn.Module]:
        """All blocks in backbone-layer order (double first)."""
        return [*self.double_blocks, *self.single_blocks]

    def init_action_io(self, seed: int = 0) -> None:
        """Fixed-seed uniform ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` init of the action input and head."""
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for lin in (self.action_in, self.action_out):
                bound = 1.0 / math.sqrt(lin.in_features)
                for p in (lin.weight, lin.bias):
                    p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) * bound)

    @torch.no_grad()
    def init_from_backbone(self, transformer, *, seed: int = 0) -> None:
        """Initialise from a :class:`~diffusers.Flux2Transformer2DModel` (the authors' rule, module docstring)."""
        cfg = self.cfg
        tc = transformer.config
        d_model = tc.num_attention_heads * tc.attention_head_dim
        if (len(transformer.transformer_blocks), len(transformer.single_transformer_blocks)) != (cfg.num_double, cfg.num_single):
            raise ValueError(
                f"init_from_backbone: the backbone has {len(transformer.transformer_blocks)} double + "
                f"{len(transformer.single_transformer_blocks)} single blocks, the expert {cfg.num_double} + {cfg.num_single}."
            )
        if (tc.num_attention_heads, tc.attention_head_dim, tc.timestep_guidance_channels) != (cfg.num_heads, cfg.head_dim, cfg.time_channels):
            raise ValueError("init_from_backbone: heads, head dim and time channels must match the backbone.")
        w, m = cfg.width, cfg.mlp_hidden
        m_bb = int(d_model * tc.mlp_ratio)
        gain = math.sqrt(d_model / w)

        def put(dst: nn.Linear | nn.RMSNorm, src: torch.Tensor, *, out=None, inp=None) -> None:
            # out / inp: (size, chunks, keep) of the resized output / input dim, None = unchanged
            t = src.detach().float()
            if out is not None:
                t = resize_dim(t, 0, *out)
            if inp is not None:
                t = resize_dim(t, 1, *inp) * gain
            if t.shape != dst.weight.shape:
                raise RuntimeError(f"init_from_backbone: resized {tuple(src.shape)} -> {tuple(t.shape)}, expected {tuple(dst.weight.shape)}")
            dst.weight.copy_(t.to(dst.weight.dtype))

        te = transformer.time_guidance_embed.timestep_embedder
        put(self.time_embed.linear_1, te.linear_1.weight, out=(w, 1, 0))
        put(self.time_embed.linear_2, te.linear_2.weight, out=(w, 1, 0), inp=(w, 1, 0))
        put(self.double_modulation, transformer.double_stream_modulation_img.linear.weight, out=(w, 6, 0), inp=(w, 1, 0))
        put(self.single_modulation, transformer.single_stream_modulation.linear.weight, out=(w, 3, 0), inp=(w, 1, 0))
        for mine, theirs in zip(self.double_blocks, transformer.transformer_blocks):
            a = theirs.attn
            put(mine.to_qkv, torch.cat([a.to_q.weight, a.to_k.weight, a.to_v.weight]), inp=(w, 1, 0))
            put(mine.norm_q, a.norm_q.weight)
            put(mine.norm_k, a.norm_k.weight)
            put(mine.to_out, a.to_out[0].weight, out=(w, 1, 0))
            put(mine.ff_in, theirs.ff.linear_in.weight, out=(m, 2, 0), inp=(w, 1, 0))
            put(mine.ff_out, theirs.ff.linear_out.weight, out=(w, 1, 0), inp=(m, 1, 0))
        inner = cfg.num_heads * cfg.head_dim
        for mine, theirs in zip(self.single_blocks, transformer.single_transformer_blocks):
            a = theirs.attn
            if a.to_qkv_mlp_proj.weight.shape[0] != 3 * inner + 2 * m_bb:
                raise RuntimeError("init_from_backbone: unexpected single-block projection size")
            put(mine.to_qkv_mlp, a.to_qkv_mlp_proj.weight, out=(m, 2, 3 * inner), inp=(w, 1, 0))
            put(mine.norm_q, a.norm_q.weight)
            put(mine.norm_k, a.norm_k.weight)
            put(mine.to_out, a.to_out.weight, out=(w, 1, 0), inp=(m, 1, inner))
        put(self.out_modulation, transformer.norm_out.linear.weight, out=(w, 2, 0), inp=(w, 1, 0))
        self.init_action_io(seed)

    def embed_time(self, t: torch.Tensor) -> torch.Tensor:
        """Action-time embedding; ``t`` in ``[0, 1]`` scaled like the backbone's (x1000)."""
        return self.time_embed(self.time_proj(t.float() * 1000.0).to(self.action_in.weight.dtype))

    def forward(
        self,
        actions: torch.Tensor,
        action_time: torch.Tensor,
        context: list[tuple[torch.Tensor, torch.Tensor]],
        context_mask: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Same contract as :meth:`nowwam.modules.ActionExpert.forward`."""
        b, _, a = actions.shape
        if a != self.cfg.action_dim:
            raise ValueError(f"MirroredActionExpert: actions last dim {a} != action_dim {self.cfg.action_dim}.")
        if len(context) != self.cfg.num_layers:
            raise ValueError(f"MirroredActionExpert has {self.cfg.num_layers} blocks but got context for {len(context)} backbone layers.")
        if action_time.shape != (b,):
            raise ValueError(f"MirroredActionExpert: action_time must be [{b}], got {tuple(action_time.shape)}.")
        x = self.action_in(actions.to(self.action_in.weight.dtype))
        temb = F.silu(self.embed_time(action_time))
        mod_d = self.double_modulation(temb)[:, None].chunk(6, dim=-1)
        mod_s = self.single_modulation(temb)[:, None].chunk(3, dim=-1)
        for i, (block, (k, v)) in enumerate(zip(self.blocks, context)):
            x = block(x, mod_d if i < self.cfg.num_double else mod_s, k, v, context_mask, rope)
        scale, shift = self.out_modulation(temb)[:, None].chunk(2, dim=-1)
        return self.action_out(self.norm_out(x) * (1 + scale) + shift)
