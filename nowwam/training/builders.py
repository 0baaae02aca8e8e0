"""Build the model and objective from typed configs."""
from __future__ import annotations

import torch

from nowwam.modules import NowWAM
from nowwam.objectives import NowWAMLoss
from nowwam.training.config import LossConfig, ModelConfig

__all__ = ["build_model", "build_loss"]


def build_model(cfg: ModelConfig, *, text_dim: int | None = None, torch_dtype: torch.dtype | None = None) -> NowWAM:
    """A :class:`NowWAM` from a :class:`ModelConfig`.

    ``pretrained=None`` builds the tiny random backbone of the family;
    ``text_dim`` overrides its text width so a tiny text encoder fits.
    A pretrained backbone is loaded pruned (only the kept blocks are read) in
    ``torch_dtype``: None keeps float32, the master weights of the training
    recipe (``train.bf16`` autocasts the compute, not the weights); pass
    ``torch.bfloat16`` for inference or a bf16-weights run.

    Examples:
        >>> build_model(ModelConfig(chunk_size=4)).chunk_size
        4
    """
    from dataclasses import asdict, is_dataclass

    # one construction rule, in the method layer, shared with the policy-folder loader (nowwam.policy_folder)
    return NowWAM.from_config(asdict(cfg) if is_dataclass(cfg) else dict(vars(cfg)), text_dim=text_dim,
                              torch_dtype=torch_dtype)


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
