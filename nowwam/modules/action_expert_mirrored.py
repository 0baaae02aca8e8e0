"""The authors' action expert: the backbone's block types mirrored 1:1 at a smaller width.

For a FLUX.2 backbone with ``D`` double-stream and ``S`` single-stream blocks
the expert has ``D`` *double-style* blocks (fused qkv, QK RMSNorm, SwiGLU
MLP, no biases) followed by ``S`` *single-style* parallel blocks (one linear
for ``[qkv ; SwiGLU in]``, one linear out over ``[attention ; MLP]``), so
expert layer ``i`` is paired with backbone layer ``i`` of the same type. As in
FLUX.2, one adaLN modulation is shared by all double blocks (``6 x width``)
and one by all single blocks (``3 x width``), the time MLP has no biases and
the output is a LayerNorm with adaLN scale/shift and a linear head.

:meth:`MirroredActionExpert.init_from_backbone` follows the authors' rule
(github xmz111/NowWAM, ``training/prepare.py``): every expert tensor but the
action encoder and the head is the backbone's tensor of the same role with
each differing dimension linearly resized *as a whole* (``align_corners=True``;
a fused projection such as a single block's ``[qkv ; MLP in]`` is one
dimension, so expert q/k/v rows read a blend of the backbone's q/k/v and MLP
rows), then a matrix whose last (input) dimension changed is multiplied by
``sqrt(orig_last / new_last)``: sqrt(3) for most tensors at the real shape,
1.5 for the double blocks' MLP output (9216 -> 4096), about 1.309 for the
single blocks' output projection (12288 -> 7168). The action encoder and the
whole head (adaLN included) take the authors' seeded uniform draw
(``training/initialization.py``, :meth:`MirroredActionExpert.init_action_io`);
the same draw goes on into the backbone's proprio (state) projection when it is
passed (``state_proj``), as their proprio encoder is drawn right after the head.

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

import numpy as np
import torch
import torch.nn.functional as F
from diffusers.models.embeddings import TimestepEmbedding, Timesteps, apply_rotary_emb
from torch import nn

from nowwam.modules.action_expert import check_expert_inputs, mixed_attention

__all__ = ["MirroredExpertConfig", "MirroredActionExpert", "resize_dim", "resize_like", "EXPERT_STYLES", "EXPERT_INITS"]

#: ``model.expert_style`` values: "generic" (ActionExpert), "mirrored" (FLUX.2's block types, this module),
#: "zimage" (Z-Image's block, :mod:`nowwam.modules.action_expert_zimage`)
EXPERT_STYLES = ("generic", "mirrored", "zimage")
#: ``model.expert_init`` values: seeded random weights, or resized from the backbone's (:meth:`MirroredActionExpert.init_from_backbone`)
EXPERT_INITS = ("random", "backbone")


def resize_dim(t: torch.Tensor, dim: int, size: int) -> torch.Tensor:
    """Linearly interpolate ``t`` along the whole of ``dim`` to ``size`` (end points kept, ``align_corners=True``).

    Examples:
        >>> resize_dim(torch.tensor([[0.0, 3.0, 6.0, 9.0]]), 1, 3).tolist()
        [[0.0, 4.5, 9.0]]
    """
    if t.shape[dim] == size:
        return t
    x = t.movedim(dim, -1)
    shape = x.shape
    y = F.interpolate(x.reshape(-1, 1, shape[-1]).float(), size=size, mode="linear", align_corners=True)
    return y.reshape(*shape[:-1], size).to(t.dtype).movedim(-1, dim)


def resize_like(src: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """The authors' backbone-to-expert resize of one tensor (github xmz111/NowWAM, ``training/prepare.py``).

    Each dimension that differs is resized as a whole (:func:`resize_dim`);
    a matrix whose last (input) dimension changed is then scaled by
    ``sqrt(src.shape[-1] / shape[-1])`` so its output keeps the variance of
    the backbone's over a narrower input.

    Examples:
        >>> resize_like(torch.ones(2, 12), (3, 3)).tolist()  # sqrt(12 / 3) = 2
        [[2.0, 2.0, 2.0], [2.0, 2.0, 2.0], [2.0, 2.0, 2.0]]
        >>> resize_like(torch.ones(4), (2,)).tolist()  # a vector: resized, not scaled
        [1.0, 1.0]
    """
    shape = tuple(shape)
    if src.ndim != len(shape):
        raise ValueError(f"resize_like: cannot resize a {src.ndim}-d tensor {tuple(src.shape)} to {shape}")
    t = src.detach().float()
    for dim, size in enumerate(shape):
        t = resize_dim(t, dim, size)
    if t.ndim >= 2 and src.shape[-1] != shape[-1]:
        t = t * math.sqrt(src.shape[-1] / shape[-1])
    return t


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
            # from scratch: the seeded action encoder / head, then adaLN-zero (every block starts as the identity)
            self.init_action_io(seed)
            for lin in (self.double_modulation, self.single_modulation, self.out_modulation):
                nn.init.zeros_(lin.weight)

    @property
    def blocks(self) -> list[nn.Module]:
        """All blocks in backbone-layer order (double first)."""
        return [*self.double_blocks, *self.single_blocks]

    def init_action_io(self, seed: int = 0, state_proj: nn.Linear | None = None) -> None:
        """The authors' seeded init of the action encoder and the whole head (``training/initialization.py``).

        ``numpy.random.default_rng(seed)`` draws ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``
        in their order: encoder weight (drawn ``[A, W]``, transposed), encoder
        bias, head linear (drawn ``[W, A]``, transposed), head adaLN (drawn
        ``[W, 2W]``, transposed, rows in their (shift, scale) order, stored
        here as (scale, shift)). Their head linear has no bias: ours is zero.

        Args:
            seed: the draw's seed (the authors': 1234, ``model.expert_init_seed``).
            state_proj: the backbone's proprio projection ``Linear(S, D)``; when
                given, the same draw goes on into it, as their proprio encoder:
                weight drawn ``[S, D]`` and transposed, then the bias ``[D]``,
                both with fan-in ``S``. None leaves it untouched.
        """
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:  # e.g. a config.json's expert_init_seed
            raise ValueError(f"MirroredActionExpert: the init seed must be an int >= 0, got {seed!r}")
        a, w = self.cfg.action_dim, self.cfg.width
        rng = np.random.default_rng(seed)

        def uniform(shape, fan_in):
            bound = 1.0 / math.sqrt(fan_in)
            return torch.from_numpy(np.ascontiguousarray(rng.uniform(-bound, bound, size=shape).astype(np.float32)))

        enc_w, enc_b = uniform((a, w), a).T, uniform((w,), a)
        head_w, ada = uniform((w, a), w).T, uniform((w, 2 * w), w).T
        shift, scale = ada.chunk(2)
        with torch.no_grad():
            for p, v in ((self.action_in.weight, enc_w), (self.action_in.bias, enc_b), (self.action_out.weight, head_w),
                         (self.out_modulation.weight, torch.cat([scale, shift]))):
                p.copy_(v)
            self.action_out.bias.zero_()
            if state_proj is not None:  # drawn after the head: their dict's order is the draw order
                s, d = state_proj.in_features, state_proj.out_features
                state_w, state_b = uniform((s, d), s).T, uniform((d,), s)
                state_proj.weight.copy_(state_w.to(state_proj.weight.dtype))
                if state_proj.bias is not None:
                    state_proj.bias.copy_(state_b.to(state_proj.bias.dtype))

    def backbone_sources(self, transformer) -> dict[str, torch.Tensor]:
        """Our parameter name -> the :class:`~diffusers.Flux2Transformer2DModel` tensor it starts from.

        The diffusers names map 1:1 onto the FLUX.2 reference names the
        authors copy from (``double_blocks.i.img_attn.qkv`` = ``to_q|to_k|to_v``,
        ``img_mlp.0`` = ``ff.linear_in``, ``single_blocks.i.linear1`` =
        ``to_qkv_mlp_proj``, ``linear2`` = ``to_out``, ``time_in`` = the timestep
        embedder, the two shared modulations).
        """
        te = transformer.time_guidance_embed.timestep_embedder
        src = {"time_embed.linear_1.weight": te.linear_1.weight, "time_embed.linear_2.weight": te.linear_2.weight,
               "double_modulation.weight": transformer.double_stream_modulation_img.linear.weight,
               "single_modulation.weight": transformer.single_stream_modulation.linear.weight}
        for i, block in enumerate(transformer.transformer_blocks):
            a = block.attn
            src.update({f"double_blocks.{i}.to_qkv.weight": torch.cat([a.to_q.weight, a.to_k.weight, a.to_v.weight]),
                        f"double_blocks.{i}.norm_q.weight": a.norm_q.weight, f"double_blocks.{i}.norm_k.weight": a.norm_k.weight,
                        f"double_blocks.{i}.to_out.weight": a.to_out[0].weight,
                        f"double_blocks.{i}.ff_in.weight": block.ff.linear_in.weight,
                        f"double_blocks.{i}.ff_out.weight": block.ff.linear_out.weight})
        for i, block in enumerate(transformer.single_transformer_blocks):
            a = block.attn
            src.update({f"single_blocks.{i}.to_qkv_mlp.weight": a.to_qkv_mlp_proj.weight,
                        f"single_blocks.{i}.norm_q.weight": a.norm_q.weight, f"single_blocks.{i}.norm_k.weight": a.norm_k.weight,
                        f"single_blocks.{i}.to_out.weight": a.to_out.weight})
        return src

    @torch.no_grad()
    def init_from_backbone(self, transformer, *, seed: int = 0, state_proj: nn.Linear | None = None) -> None:
        """Initialise from a :class:`~diffusers.Flux2Transformer2DModel` (the authors' rule, module docstring).

        ``seed`` and ``state_proj`` (the backbone's proprio projection, drawn
        from the same seeded draw) as in :meth:`init_action_io`.
        """
        cfg = self.cfg
        tc = transformer.config
        if (len(transformer.transformer_blocks), len(transformer.single_transformer_blocks)) != (cfg.num_double, cfg.num_single):
            raise ValueError(
                f"init_from_backbone: the backbone has {len(transformer.transformer_blocks)} double + "
                f"{len(transformer.single_transformer_blocks)} single blocks, the expert {cfg.num_double} + {cfg.num_single}."
            )
        if (tc.num_attention_heads, tc.attention_head_dim, tc.timestep_guidance_channels) != (cfg.num_heads, cfg.head_dim, cfg.time_channels):
            raise ValueError("init_from_backbone: heads, head dim and time channels must match the backbone.")
        params = dict(self.named_parameters())
        for name, src in self.backbone_sources(transformer).items():
            dst = params[name]
            dst.copy_(resize_like(src, tuple(dst.shape)).to(dst.dtype))
        self.init_action_io(seed, state_proj=state_proj)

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
        check_expert_inputs(self, actions, action_time, context, self.cfg.num_layers)
        x = self.action_in(actions.to(self.action_in.weight.dtype))
        temb = F.silu(self.embed_time(action_time))
        mod_d = self.double_modulation(temb)[:, None].chunk(6, dim=-1)
        mod_s = self.single_modulation(temb)[:, None].chunk(3, dim=-1)
        for i, (block, (k, v)) in enumerate(zip(self.blocks, context)):
            x = block(x, mod_d if i < self.cfg.num_double else mod_s, k, v, context_mask, rope)
        scale, shift = self.out_modulation(temb)[:, None].chunk(2, dim=-1)
        return self.action_out(self.norm_out(x) * (1 + scale) + shift)
