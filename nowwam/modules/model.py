"""The NowWAM network: a generative backbone plus a depth-matched action expert."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from nowwam.modules.action_expert import ActionExpert, ActionExpertConfig
from nowwam.modules.action_expert_mirrored import EXPERT_INITS, EXPERT_STYLES, MirroredActionExpert, MirroredExpertConfig
from nowwam.modules.action_expert_zimage import ZImageActionExpert, ZImageExpertConfig
from nowwam.modules.action_heads import ActionHead, make_action_head
from nowwam.modules.backbones import BackboneOutput, GenerativeBackbone, backbone_class, make_backbone

__all__ = ["NowWAM", "NowWAMOutput", "MODEL_BOUNDS", "ARCHITECTURE_BOUNDS", "check_model_sizes",
           "backbone_architecture"]

#: largest value a model config may ask for: a config read from a policy folder is checked against these
#: before anything is built (the real FLUX.2-klein-4B and Z-Image sit far below every bound)
MODEL_BOUNDS: dict[str, int] = {
    "expert_width": 16384, "action_dim": 4096, "chunk_size": 4096, "state_dim": 65536, "flow_steps": 1000,
    "keep_double": 1024, "keep_single": 1024, "keep_layers": 1024,
}
#: bounds of the backbone's architecture (a diffusers transformer config): layer counts, then any other int
ARCHITECTURE_BOUNDS: dict[str, int] = {"layers": 1024, "int": 65536}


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
        expert_style: ``"generic"`` (:class:`ActionExpert`, one block type),
            ``"mirrored"`` (the authors': FLUX.2's double/single block types
            mirrored 1:1, :class:`~nowwam.modules.action_expert_mirrored.MirroredActionExpert`)
            or ``"zimage"`` (the authors' Z-Image expert: Z-Image's block at
            the expert's width, :class:`~nowwam.modules.action_expert_zimage.ZImageActionExpert`).
        expert_init: ``"random"`` or ``"backbone"`` (mirrored only: every
            expert tensor but the action input/head resized from the
            backbone's, the authors' rule).
        expert_seed: seed of the action input/head init of the mirrored expert (``model.expert_init_seed``;
            with ``expert_init="backbone"`` the proprio projection is drawn from it too).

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
        if expert_init not in EXPERT_INITS:
            raise ValueError(f"NowWAM: expert_init must be one of {EXPERT_INITS}, got {expert_init!r}.")
        if expert_style == "zimage":
            if expert_init != "random":
                raise ValueError("NowWAM: expert_init='backbone' is not defined for expert_style='zimage' (the "
                                 "authors' public code initialises only the FLUX.2 expert from its backbone).")
            self.expert = ZImageActionExpert(
                ZImageExpertConfig.for_backbone(backbone, width=width, action_dim=action_dim, chunk_size=chunk_size))
        elif expert_style == "generic":
            if expert_init != "random":
                raise ValueError("NowWAM: expert_init='backbone' needs expert_style='mirrored' (the generic expert has no backbone counterpart).")
            self.expert = ActionExpert(
                ActionExpertConfig.for_backbone(backbone, width=width, action_dim=action_dim, chunk_size=chunk_size)
            )
        else:
            cfg = MirroredExpertConfig.for_backbone(backbone, width=width, action_dim=action_dim, chunk_size=chunk_size)
            self.expert = MirroredActionExpert(cfg, seed=expert_seed)
            if expert_init == "backbone":
                # the proprio projection is drawn from the same seeded draw, after the head (the authors' rule)
                self.expert.init_from_backbone(backbone.transformer, seed=expert_seed,
                                               state_proj=getattr(backbone, "state_proj", None))
        self.expert_style = expert_style
        self.head = make_action_head(head, **(head_kwargs or {}))

    @classmethod
    def tiny(cls, backbone: str = "flux2", state_dim: int | None = 8, expert_width: int = 32, **kwargs) -> "NowWAM":
        """A small random model for tests and CPU runs; ``backbone`` picks the family."""
        return cls(make_backbone(backbone, state_dim=state_dim), expert_width=expert_width, **kwargs)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], *, text_dim: int | None = None,
                    backbone_config: Mapping[str, Any] | None = None,
                    torch_dtype: torch.dtype | None = None) -> "NowWAM":
        """Build from a model config (``ModelConfig`` fields as a dict, see ``nowwam.training.build_model``).

        ``pretrained=None`` builds the tiny random backbone of the family;
        ``text_dim`` overrides its text width so a tiny text encoder fits.
        ``backbone_config`` (:func:`backbone_architecture` of a trained model)
        builds that exact transformer with random weights instead, without
        reading ``pretrained``: a policy folder's weights then fill it.
        A ``pretrained`` backbone is read block by block, only the kept blocks,
        straight into ``torch_dtype`` (None: float32; see
        :mod:`nowwam.modules.backbones.pruned_load`); the whole model is then
        in ``torch_dtype``.

        Examples:
            >>> NowWAM.from_config({"chunk_size": 4}).chunk_size
            4
        """
        get = cfg.get
        name = get("backbone", "flux2")
        family = backbone_class(name)  # what differs per family lives on its class (an unknown one is named)
        kwargs: dict = {"state_dim": get("state_dim", 8)}
        pretrained = None if backbone_config is not None else get("pretrained")
        if backbone_config is not None:
            kwargs.update(backbone_config)
        elif pretrained is None:
            kwargs.update(get("tiny_kwargs") or {})
            if text_dim is not None:
                kwargs[family.tiny_text_dim_kwarg] = text_dim
        else:
            kwargs.update(family.pruning_kwargs(cfg))
        rope_slots = get("rope_slots", "sequence")
        kwargs.update(family.rope_slot_kwargs(rope_slots))
        if pretrained is not None and torch_dtype is not None:
            kwargs["torch_dtype"] = torch_dtype  # loaded in it, never as a full float32 copy first
        backbone = make_backbone(name, pretrained, **kwargs)
        backbone.apply_rope_slots(rope_slots)
        if get("gradient_checkpointing", False):
            inner = getattr(backbone, "transformer", None)
            if inner is None or not hasattr(inner, "enable_gradient_checkpointing"):
                raise ValueError(f"backbone {name!r} does not support gradient checkpointing")
            inner.enable_gradient_checkpointing()
        head = get("head", "regression")
        head_kwargs = ({"num_steps": get("flow_steps", 4), "shift": get("flow_shift", 5.0),
                        "loss_weighting": get("flow_loss_weighting", "none")} if head == "flow" else None)
        model = cls(backbone, head=head, expert_width=get("expert_width", 32), action_dim=get("action_dim", 7),
                    chunk_size=get("chunk_size", 16), head_kwargs=head_kwargs,
                    expert_style=get("expert_style", "generic"), expert_init=get("expert_init", "random"),
                    expert_seed=get("expert_init_seed", 0))
        return model if torch_dtype is None else model.to(torch_dtype)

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


def backbone_architecture(model: NowWAM) -> dict[str, Any]:
    """The backbone transformer's constructor config (JSON values, no ``_``-private entries such as a local path).

    With it, :meth:`NowWAM.from_config` rebuilds the same (pruned) transformer without the pretrained files.

    Examples:
        >>> arch = backbone_architecture(NowWAM.tiny())
        >>> arch["num_layers"], "_name_or_path" in arch
        (2, False)
    """
    config = getattr(getattr(model.backbone, "transformer", None), "config", None)
    if config is None:
        raise TypeError(f"{type(model.backbone).__name__} has no diffusers transformer config to store")
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dict(config).items() if not k.startswith("_")}


def check_model_sizes(cfg: Mapping[str, Any], backbone_config: Mapping[str, Any] | None = None,
                      *, where: str = "model config") -> None:
    """Refuse a config whose sizes exceed :data:`MODEL_BOUNDS` / :data:`ARCHITECTURE_BOUNDS`, before building it.

    Args:
        cfg: the model config (``ModelConfig`` fields as a dict); its
            ``tiny_kwargs`` count as a backbone architecture.
        backbone_config: a stored :func:`backbone_architecture`.
        where: named in the error (e.g. the ``config.json`` path).

    Examples:
        >>> check_model_sizes({"chunk_size": 16, "tiny_kwargs": {"num_layers": 2}})
        >>> check_model_sizes({"tiny_kwargs": {"num_layers": 100_000}})
        Traceback (most recent call last):
        ...
        ValueError: model config: model.tiny_kwargs.num_layers=100000 is beyond the bound 1024 of a NowWAM model
    """
    def refuse(key: str, value: Any, bound: Any) -> None:
        raise ValueError(f"{where}: {key}={value!r} is beyond the bound {bound} of a NowWAM model")

    if not isinstance(cfg, Mapping):
        raise ValueError(f"{where}: the model config must be a dict, got {type(cfg).__name__}")
    for key, bound in MODEL_BOUNDS.items():
        value = cfg.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= bound:
            refuse(f"model.{key}", value, f"0..{bound}")
    for prefix, arch in (("model.tiny_kwargs", cfg.get("tiny_kwargs")), ("backbone.config", backbone_config)):
        if arch is None:
            continue
        if not isinstance(arch, Mapping):
            raise ValueError(f"{where}: {prefix} must be a dict, got {type(arch).__name__}")
        for key, value in arch.items():
            values = value if isinstance(value, (list, tuple)) else [value]
            for v in values:
                if isinstance(v, bool) or not isinstance(v, int):
                    continue
                bound = ARCHITECTURE_BOUNDS["layers" if "layers" in key else "int"]
                if not -1 <= v <= bound:
                    refuse(f"{prefix}.{key}", value, bound)


def _check_latent(latent: torch.Tensor, name: str) -> None:
    if not torch.is_floating_point(latent):
        raise TypeError(f"NowWAM: {name} must be a floating-point latent [B, C, H, W], got {latent.dtype} "
                        "(encode images with a latent encoder first).")
    if latent.ndim == 0 or latent.shape[0] == 0:
        raise ValueError(f"NowWAM: {name} has an empty batch (shape {tuple(latent.shape)}).")
