"""Build the model and objective from typed configs."""
from __future__ import annotations

import torch

from nowwam.modules import NowWAM, make_backbone
from nowwam.objectives import NowWAMLoss
from nowwam.training.config import LossConfig, ModelConfig

__all__ = ["build_model", "build_loss"]


def build_model(cfg: ModelConfig, *, text_dim: int | None = None) -> NowWAM:
    """A :class:`NowWAM` from a :class:`ModelConfig`.

    ``pretrained=None`` builds the tiny random backbone of the family;
    ``text_dim`` overrides its text width so a tiny text encoder fits.

    Examples:
        >>> build_model(ModelConfig(chunk_size=4)).chunk_size
        4
    """
    kwargs: dict = {"state_dim": cfg.state_dim}
    if cfg.pretrained is None:
        kwargs.update(cfg.tiny_kwargs)
        if text_dim is not None:
            kwargs[{"flux2": "joint_attention_dim", "zimage": "cap_feat_dim"}.get(cfg.backbone, "text_dim")] = text_dim
    else:
        if cfg.backbone == "flux2":
            kwargs.update(keep_double=cfg.keep_double, keep_single=cfg.keep_single)
        elif cfg.keep_layers is not None:
            kwargs["keep_layers"] = cfg.keep_layers
    rope_slots = getattr(cfg, "rope_slots", "sequence")
    if rope_slots != "sequence":
        if cfg.backbone != "flux2":
            raise ValueError(f"model.rope_slots={rope_slots!r} is defined for FLUX.2 only; {cfg.backbone!r} uses 'sequence'.")
        kwargs["rope_slots"] = rope_slots
    backbone = make_backbone(cfg.backbone, cfg.pretrained, **kwargs)
    if cfg.gradient_checkpointing:
        inner = getattr(backbone, "transformer", None)
        if inner is None or not hasattr(inner, "enable_gradient_checkpointing"):
            raise ValueError(f"backbone {cfg.backbone!r} does not support gradient checkpointing")
        inner.enable_gradient_checkpointing()
    head_kwargs = ({"num_steps": cfg.flow_steps, "shift": cfg.flow_shift,
                    "loss_weighting": getattr(cfg, "flow_loss_weighting", "none")} if cfg.head == "flow" else None)
    return NowWAM(
        backbone,
        head=cfg.head,
        expert_width=cfg.expert_width,
        action_dim=cfg.action_dim,
        chunk_size=cfg.chunk_size,
        head_kwargs=head_kwargs,
        expert_style=getattr(cfg, "expert_style", "generic"),
        expert_init=getattr(cfg, "expert_init", "random"),
    )


def build_loss(model: NowWAM, cfg: LossConfig, *, apply_noiser: bool = True,
               generator: torch.Generator | None = None) -> NowWAMLoss:
    """A :class:`NowWAMLoss` from a :class:`LossConfig`."""
    return NowWAMLoss(
        model,
        visual_target=cfg.visual_target,
        target_offset=cfg.target_offset,
        sigma_sampling=cfg.sigma_sampling,
        shift=cfg.shift,
        visual_loss=cfg.visual_loss,
        lambda_vis=cfg.lambda_vis,
        lambda_act=cfg.lambda_act,
        apply_noiser=apply_noiser,
        generator=generator,
    )
