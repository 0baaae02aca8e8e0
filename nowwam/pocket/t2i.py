"""Train the pocket DiT: a tiny ``Flux2Transformer2DModel`` as rectified-flow text-to-image.

The transformer has exactly the architecture of the tutorial's default
backbone (:data:`~nowwam.modules.backbones.flux2.TINY_FLUX2_CONFIG` with the
tutorial's size overrides), and is trained through
:class:`~nowwam.modules.backbones.Flux2Backbone` -- the wrapper NowWAM fine-tunes
it with, so text padding is masked the same way in pretraining and in
fine-tuning. Targets follow the backbone's convention: ``x_s = (1 - s) z + s e``
and the velocity ``e - z``; the flow maths is :mod:`nowwam.modules.flow`'s.

Classifier-free guidance (Ho & Salimans, 2022): a share of the training captions
(``caption_dropout``) is replaced by the empty caption, so the same network learns
the unconditional flow too; sampling then extrapolates from it toward the caption,
``v = v_null + w (v_text - v_null)``. Without it a DiT this small learns little more
than each caption's mean frame.

Tutorial infrastructure, not part of the library API (see :mod:`nowwam.pocket`).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import Flux2Transformer2DModel
from torch import Tensor

from nowwam.modules.backbones.flux2 import TINY_FLUX2_CONFIG, Flux2Backbone
from nowwam.modules.flow import euler_sigmas, euler_step, interpolate, logit_normal_sigma, velocity_target
from nowwam.pocket.budget import Budget, cosine_to_tenth
from nowwam.progress_bar import progress_bar

__all__ = ["T2IConfig", "make_transformer", "flow_loss", "train_t2i", "sample_latents"]


@dataclass(frozen=True)
class T2IConfig:
    """Architecture and training budget of the pocket DiT.

    Attributes:
        num_attention_heads, attention_head_dim, num_layers, num_single_layers:
            transformer size (the tutorial's ``cpu_default`` backbone).
        batch_size: latents per step.
        lr: AdamW learning rate (cosine decay to 10 % over the budget).
        minutes: wall-clock cap (0: none).
        max_steps: step budget; training stops at whichever comes first.
        eval_every: steps between held-out evaluations; the weights with the
            best held-out loss are kept.
        sample_steps: Euler steps of :func:`sample_latents`.
        caption_dropout: share of training captions replaced by the empty one
            (classifier-free guidance; 0 trains a text-only model).
        guidance_scale: guidance weight of the samples the build shows (1: none).
        seed: initialisation / noise seed.
    """

    num_attention_heads: int = 4
    attention_head_dim: int = 16
    num_layers: int = 2
    num_single_layers: int = 2
    batch_size: int = 64
    lr: float = 1e-3
    minutes: float = 10.0
    max_steps: int | None = 4000
    eval_every: int = 100
    sample_steps: int = 30
    caption_dropout: float = 0.1
    guidance_scale: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"T2IConfig.max_steps must be positive or None (no step budget), got {self.max_steps}")
        if self.minutes <= 0 and not self.max_steps:
            raise ValueError("T2IConfig: give a step budget (max_steps) or a positive wall-clock cap (minutes)")
        if not 0.0 <= self.caption_dropout < 1.0:
            raise ValueError(f"T2IConfig.caption_dropout must be in [0, 1), got {self.caption_dropout!r}")
        if self.guidance_scale < 0:
            raise ValueError(f"T2IConfig.guidance_scale must be >= 0, got {self.guidance_scale!r}")
        if self.attention_head_dim != sum(TINY_FLUX2_CONFIG["axes_dims_rope"]):
            raise ValueError(f"T2IConfig.attention_head_dim must equal the RoPE size "
                             f"{sum(TINY_FLUX2_CONFIG['axes_dims_rope'])}, got {self.attention_head_dim}")


def make_transformer(cfg: T2IConfig, *, in_channels: int, text_dim: int) -> Flux2Transformer2DModel:
    """A freshly initialised tiny ``Flux2Transformer2DModel``.

    Examples:
        >>> m = make_transformer(T2IConfig(), in_channels=128, text_dim=48)
        >>> m.config.num_attention_heads, m.config.joint_attention_dim, len(m.single_transformer_blocks)
        (4, 48, 2)
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return Flux2Transformer2DModel(**{
            **TINY_FLUX2_CONFIG,
            "in_channels": in_channels,
            "out_channels": None,
            "joint_attention_dim": text_dim,
            "num_attention_heads": cfg.num_attention_heads,
            "attention_head_dim": cfg.attention_head_dim,
            "num_layers": cfg.num_layers,
            "num_single_layers": cfg.num_single_layers,
        })


def flow_loss(backbone: Flux2Backbone, z: Tensor, text: Tensor, mask: Tensor, sigma: Tensor, noise: Tensor) -> Tensor:
    """Rectified-flow MSE between predicted and true velocity ``noise - z`` at noise level ``sigma``."""
    velocity = backbone(interpolate(z, noise, sigma), text, mask, sigma).velocity
    return F.mse_loss(velocity, velocity_target(z, noise))


def _sigmas(n: int, g: torch.Generator) -> Tensor:
    return logit_normal_sigma(n, generator=g)


@torch.no_grad()
def _held_out_loss(backbone, z, text, mask, task, generator_seed: int, batch: int = 256) -> float:
    g = torch.Generator().manual_seed(generator_seed)  # the same noise at every evaluation
    sigma, noise = _sigmas(len(z), g), torch.randn(z.shape, generator=g)
    total = 0.0
    for i in range(0, len(z), batch):
        sl = slice(i, i + batch)
        total += float(flow_loss(backbone, z[sl], text[task[sl]], mask[task[sl]], sigma[sl], noise[sl])) * len(z[sl])
    return total / len(z)


def train_t2i(
    backbone: Flux2Backbone,
    latents: Tensor,
    task_index: Tensor,
    text: Tensor,
    mask: Tensor,
    held_out: Tensor,
    cfg: T2IConfig,
    *,
    null_text: Tensor | None = None,
    null_mask: Tensor | None = None,
    progress: bool = True,
) -> dict:
    """Train ``backbone`` in place; the best held-out weights are loaded at the end.

    Args:
        backbone: a :class:`Flux2Backbone` built with ``state_dim=None``.
        latents: normalised VAE latents ``[N, C, h, w]`` of every frame.
        task_index: ``[N]`` caption index of every frame.
        text, mask: frozen text features ``[T, L, D]`` / ``[T, L]`` of the captions.
        held_out: indices of held-out frames (the rest train).
        cfg: budget and optimiser.
        null_text, null_mask: ``[1, L, D]`` / ``[1, L]`` features of the empty caption; with
            ``cfg.caption_dropout > 0`` that share of every batch is trained on them.

    Returns:
        ``{steps, seconds, best_step, held_out_loss_initial, held_out_loss_best, history}``.
    """
    n = len(latents)
    is_held = torch.zeros(n, dtype=torch.bool)
    is_held[held_out] = True
    train_idx = (~is_held).nonzero().flatten()
    if len(train_idx) == 0 or len(held_out) == 0:
        raise ValueError("train_t2i: need training and held-out frames")
    if cfg.caption_dropout > 0 and (null_text is None or null_mask is None):
        raise ValueError(f"train_t2i: caption_dropout={cfg.caption_dropout} needs the empty caption's features "
                         "(null_text, null_mask)")
    z_ho, task_ho = latents[held_out], task_index[held_out]
    g = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.AdamW(backbone.parameters(), lr=cfg.lr, weight_decay=0.0)
    backbone.eval()
    best = _held_out_loss(backbone, z_ho, text, mask, task_ho, cfg.seed + 1)
    initial, best_step, best_state = best, 0, copy.deepcopy(backbone.state_dict())
    history: list[dict] = [{"step": 0, "seconds": 0.0, "held_out_loss": best}]
    backbone.train()
    bar = progress_bar(total=cfg.max_steps, desc="[pocket] dit", unit="step", disable=not progress, dynamic_ncols=True,
               mininterval=5.0)
    budget = Budget(cfg.minutes, cfg.max_steps)
    step = 0
    while True:
        frac = budget.progress(step)
        if frac is None:
            break
        for group in opt.param_groups:
            group["lr"] = cosine_to_tenth(cfg.lr, frac) * min(1.0, (step + 1) / 50)
        idx = train_idx[torch.randint(len(train_idx), (cfg.batch_size,), generator=g)]
        z = latents[idx]
        t = task_index[idx]
        cond, cond_mask = text[t], mask[t]
        if cfg.caption_dropout > 0:
            drop = torch.rand(len(z), generator=g) < cfg.caption_dropout
            cond = torch.where(drop[:, None, None], null_text.to(cond.dtype), cond)
            cond_mask = torch.where(drop[:, None], null_mask.to(cond_mask.dtype), cond_mask)
        loss = flow_loss(backbone, z, cond, cond_mask, _sigmas(len(z), g), torch.randn(z.shape, generator=g))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(backbone.parameters(), 1.0)
        opt.step()
        step += 1
        entry = {"step": step, "seconds": round(budget.elapsed(), 1), "loss": loss.item()}
        if step % cfg.eval_every == 0:
            backbone.eval()
            entry["held_out_loss"] = _held_out_loss(backbone, z_ho, text, mask, task_ho, cfg.seed + 1)
            backbone.train()
            if entry["held_out_loss"] < best:
                best, best_step, best_state = entry["held_out_loss"], step, copy.deepcopy(backbone.state_dict())
            bar.set_postfix_str(f"held-out {entry['held_out_loss']:.4f} (best {best:.4f} @ {best_step})", refresh=False)
        history.append(entry)
        bar.update(1)
    bar.close()
    backbone.load_state_dict(best_state)
    backbone.eval()
    return {"steps": step, "seconds": round(budget.elapsed(), 1), "best_step": best_step,
            "held_out_loss_initial": initial, "held_out_loss_best": best, "history": history}


@torch.no_grad()
def sample_latents(backbone: Flux2Backbone, text: Tensor, mask: Tensor, shape: tuple[int, int, int], *,
                   steps: int = 30, generator: torch.Generator | None = None, guidance_scale: float = 1.0,
                   null_text: Tensor | None = None, null_mask: Tensor | None = None) -> Tensor:
    """Euler integration of the learned flow from noise (``s = 1``) to data (``s = 0``).

    Args:
        backbone: the trained backbone.
        text, mask: ``[B, L, D]`` / ``[B, L]`` text features, one sample per row.
        shape: ``(C, h, w)`` of one latent.
        steps: Euler steps.
        generator: noise generator.
        guidance_scale: classifier-free guidance weight ``w`` (1: the conditional flow alone).
        null_text, null_mask: ``[1, L, D]`` / ``[1, L]`` empty-caption features, needed when
            ``guidance_scale != 1``.

    Returns:
        latents ``[B, C, h, w]`` (decode them with the pocket VAE).

    Examples:
        >>> from nowwam.modules.backbones import Flux2Backbone
        >>> bb = Flux2Backbone(make_transformer(T2IConfig(), in_channels=8, text_dim=12), state_dim=None)
        >>> text, mask = torch.randn(2, 5, 12), torch.ones(2, 5, dtype=torch.bool)
        >>> z = sample_latents(bb, text, mask, (8, 2, 2), steps=2, guidance_scale=3.0,
        ...                    null_text=torch.zeros(1, 5, 12), null_mask=mask[:1])
        >>> z.shape
        torch.Size([2, 8, 2, 2])
    """
    guided = guidance_scale != 1.0
    if guided and (null_text is None or null_mask is None):
        raise ValueError(f"sample_latents: guidance_scale={guidance_scale} needs null_text and null_mask")
    x = torch.randn((text.shape[0], *shape), generator=generator)
    levels = euler_sigmas(steps)
    b = len(x)
    if guided:  # one batch of 2B: the caption rows, then the empty caption's
        text = torch.cat([text, null_text.expand(b, -1, -1).to(text.dtype)])
        mask = torch.cat([mask, null_mask.expand(b, -1).to(mask.dtype)])
    for s, s_next in zip(levels[:-1], levels[1:]):
        if guided:
            v_text, v_null = backbone(torch.cat([x, x]), text, mask, s.expand(2 * b)).velocity.chunk(2)
            v = v_null + guidance_scale * (v_text - v_null)
        else:
            v = backbone(x, text, mask, s.expand(b)).velocity
        x = euler_step(x, v, s, s_next)
    return x
