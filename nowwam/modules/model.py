"""The NowWAM network: a generative backbone plus a depth-matched action expert."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from nowwam.modules.action_expert import ActionExpert, ActionExpertConfig
from nowwam.modules.action_expert_mirrored import EXPERT_STYLES, MirroredActionExpert, MirroredExpertConfig
from nowwam.modules.action_heads import ActionHead, make_action_head
from nowwam.modules.backbones import BackboneOutput, GenerativeBackbone, make_backbone

__all__ = ["NowWAM", "NowWAMOutput"]


@dataclass
class NowWAMOutput:
    """Training-time outputs of :meth:`NowWAM.forward`."""

    velocity: torch.Tensor | None
    action_prediction: torch.Tensor
    backbone: BackboneOutput


class NowWAM(nn.Module):
    """Backbone + action expert + action head.

    Args:
        backbone: any :class:`~nowwam.modules.backbones.GenerativeBackbone`.
        head: ``"regression"`` (LIBERO), ``"flow"`` (RoboCasa) or an ActionHead.
        expert_width: the action DiT's hidden size; None takes the backbone's
            ``default_expert_width`` (the authors': 1024 for FLUX.2, 1280 for Z-Image).
        action_dim, chunk_size: the action chunk's shape (default 16 x 7).
        head_kwargs: options of the head (``num_steps``, ``shift`` for flow).
        expert_style: ``"generic"`` (:class:`ActionExpert`, one block type) or
            ``"mirrored"`` (the authors': FLUX.2's double/single block types
            mirrored 1:1, :class:`~nowwam.modules.action_expert_mirrored.MirroredActionExpert`).
        expert_init: ``"random"`` or ``"backbone"`` (mirrored only: every
            expert tensor but the action input/head resized from the
            backbone's, the authors' rule).
        expert_seed: seed of the action input/head init of the mirrored expert.

    Examples:
        >>> model = NowWAM.tiny()
        >>> lat, txt = torch.randn(2, 128, 2, 4), torch.randn(2, 6, 48)
        >>> mask, state = torch.ones(2, 6, dtype=torch.bool), torch.randn(2, 8)
        >>> model.act(lat, txt, mask, state).shape
        torch.Size([2, 16, 7])
    """

    def __init__(
        self,
        backbone: GenerativeBackbone,
        *,
        head: str | ActionHead = "regression",
        expert_width: int | None = None,
        action_dim: int = 7,
        chunk_size: int = 16,
        head_kwargs: dict | None = None,
        expert_style: str = "generic",
        expert_init: str = "random",
        expert_seed: int = 0,
    ) -> None:
        for name, value in (("action_dim", action_dim), ("chunk_size", chunk_size), ("expert_width", expert_width)):
            if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                raise ValueError(f"NowWAM: {name} must be an int >= 1, got {value!r}.")
        super().__init__()
        self.backbone = backbone
        width = backbone.default_expert_width if expert_width is None else expert_width
        if expert_style not in EXPERT_STYLES:
            raise ValueError(f"NowWAM: expert_style must be one of {EXPERT_STYLES}, got {expert_style!r}.")
        if expert_init not in ("random", "backbone"):
            raise ValueError(f"NowWAM: expert_init must be 'random' or 'backbone', got {expert_init!r}.")
        if expert_style == "generic":
            if expert_init != "random":
                raise ValueError("NowWAM: expert_init='backbone' needs expert_style='mirrored' (the generic expert has no backbone counterpart).")
            self.expert = ActionExpert(
                ActionExpertConfig.for_backbone(backbone, width=width, action_dim=action_dim, chunk_size=chunk_size)
            )
        else:
            cfg = MirroredExpertConfig.for_backbone(backbone, width=width, action_dim=action_dim, chunk_size=chunk_size)
            self.expert = MirroredActionExpert(cfg, seed=expert_seed)
            if expert_init == "backbone":
                self.expert.init_from_backbone(backbone.transformer, seed=expert_seed)
        self.expert_style = expert_style
        self.head = make_action_head(head, **(head_kwargs or {}))

    @classmethod
    def tiny(cls, backbone: str = "flux2", state_dim: int | None = 8, expert_width: int = 32, **kwargs) -> "NowWAM":
        """A small random model for tests and CPU runs; ``backbone`` picks the family."""
        return cls(make_backbone(backbone, state_dim=state_dim), expert_width=expert_width, **kwargs)

    @property
    def action_dim(self) -> int:
        return self.expert.cfg.action_dim

    @property
    def chunk_size(self) -> int:
        return self.expert.cfg.chunk_size

    def _predictor(self, ctx: BackboneOutput):
        chunk = self.chunk_size
        ids = self.backbone.action_position_ids(chunk, ctx.text_length, device=ctx.context_mask.device)
        rope = self.backbone.rope(ids)

        def predict(actions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.expert(actions, t, ctx.context, ctx.context_mask, rope)

        return predict

    def forward(
        self,
        latent: torch.Tensor,
        text_embeds: torch.Tensor,
        text_mask: torch.Tensor,
        sigma: torch.Tensor,
        state: torch.Tensor | None,
        action_input: torch.Tensor,
        action_time: torch.Tensor,
        *,
        target_latent: torch.Tensor | None = None,
        compute_velocity: bool = True,
    ) -> NowWAMOutput:
        """One joint training pass.

        Args:
            latent, text_embeds, text_mask, sigma, state, target_latent: as in
                :meth:`GenerativeBackbone.forward` (``latent`` is the noisy
                current stream in NowWAM mode).
            action_input: the expert's input chunk ``[B, T, A]`` (from the
                head's noiser: pure noise for regression, ``x_t`` for flow).
            action_time: ``[B]`` action time of ``action_input``.
        """
        _check_latent(latent, "latent")
        if action_input.ndim != 3 or action_input.shape[1:] != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"NowWAM: action chunk must be [B, {self.chunk_size}, {self.action_dim}], got {tuple(action_input.shape)}."
            )
        ctx = self.backbone(
            latent, text_embeds, text_mask, sigma, state, target_latent=target_latent, compute_velocity=compute_velocity
        )
        pred = self._predictor(ctx)(action_input, action_time)
        return NowWAMOutput(ctx.velocity, pred, ctx)

    def act(
        self,
        latent: torch.Tensor,
        text_embeds: torch.Tensor,
        text_mask: torch.Tensor,
        state: torch.Tensor | None,
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Inference: one clean backbone pass (sigma = 0), then the head's step(s)."""
        _check_latent(latent, "latent")
        b = latent.shape[0]
        sigma = torch.zeros(b, device=latent.device, dtype=latent.dtype)
        ctx = self.backbone(latent, text_embeds, text_mask, sigma, state, compute_velocity=False)
        like = torch.empty(b, self.chunk_size, self.action_dim, device=latent.device, dtype=latent.dtype)
        return self.head.sample(self._predictor(ctx), like, generator)


def _check_latent(latent: torch.Tensor, name: str) -> None:
    if not torch.is_floating_point(latent):
        raise TypeError(f"NowWAM: {name} must be a floating-point latent [B, C, H, W], got {latent.dtype} "
                        "(encode images with a latent encoder first).")
    if latent.ndim == 0 or latent.shape[0] == 0:
        raise ValueError(f"NowWAM: {name} has an empty batch (shape {tuple(latent.shape)}).")
