"""What every generative backbone provides to NowWAM.

A backbone is a pretrained image DiT (FLUX.2, Z-Image, ...) wrapped so that:

* one call denoises a latent at per-sample noise level ``sigma`` (``sigma = 0``
  clean, ``sigma = 1`` noise) and returns the velocity ``noise - latent`` in the
  latent's own layout, whatever the wrapped model's native time/sign
  conventions are;
* the same call returns, for every attention layer, the post-RoPE keys and
  values of the *context* tokens (text, proprio token and the current image)
  and a mask of which context tokens are real. The action expert attends to
  exactly these;
* its RoPE can embed action positions, so action tokens share the backbone's
  positional geometry.

A new backbone subclasses :class:`GenerativeBackbone`, implements
:meth:`GenerativeBackbone._run` (tokens in, velocity and records out) and
:meth:`GenerativeBackbone.rope`, and sets the ``num_layers`` / ``num_heads`` /
``head_dim`` / ``text_dim`` attributes. Inserting the proprio token, building
masks and validating inputs are shared here.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from nowwam.modules.backbones.recording import KVRecorder, LayerRecord
from nowwam.modules.checks import value_checks_enabled

__all__ = ["BackboneOutput", "GenerativeBackbone", "insert_state_token", "select_blocks"]


@dataclass
class BackboneOutput:
    """Result of one backbone pass.

    Attributes:
        velocity: predicted ``noise - latent`` for the denoised stream, same
            shape as the latent that was noised.
        context: per layer ``(key, value)`` ``[B, S_ctx, H, D]`` of the context
            tokens ``[text + state | current image]``.
        context_mask: ``bool [B, S_ctx]``, True where a context token is real.
        text_length: number of text (+ state) positions at the front of the
            context; action position ids start after it.
        records: the raw per-layer records (with queries/outputs in debug mode).
    """

    velocity: torch.Tensor | None
    context: list[tuple[torch.Tensor, torch.Tensor]]
    context_mask: torch.Tensor
    text_length: int
    records: list[LayerRecord]


def insert_state_token(
    text: torch.Tensor, text_mask: torch.Tensor, state_token: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Place one token right after each sample's valid text tokens.

    The sequence grows by one position; padding stays at the end, so
    position ids can remain shared across the batch.

    Args:
        text: ``[B, L, D]`` right-padded text features.
        text_mask: ``bool [B, L]``, True for real tokens (a prefix per row).
        state_token: ``[B, D]`` or None (then the inputs are returned unchanged).

    Examples:
        >>> t = torch.arange(6.).reshape(1, 3, 2)
        >>> m = torch.tensor([[True, True, False]])
        >>> out, mask = insert_state_token(t, m, torch.full((1, 2), -1.))
        >>> out[0, :, 0].tolist(), mask.tolist()
        ([0.0, 2.0, -1.0, 4.0], [[True, True, True, False]])
    """
    if state_token is None:
        return text, text_mask
    b, length, dim = text.shape
    valid = text_mask.sum(-1)  # [B]
    pos = torch.arange(length + 1, device=text.device).expand(b, -1)
    # source index into the text for every output slot; the state slot reads 0 and is overwritten
    src = torch.where(pos < valid[:, None], pos, pos - 1).clamp(min=0)
    out = text.gather(1, src[..., None].expand(-1, -1, dim))
    is_state = pos == valid[:, None]
    out = torch.where(is_state[..., None], state_token[:, None, :].to(out.dtype), out)
    mask = pos <= valid[:, None]
    return out, mask


def select_blocks(n: int, keep, what: str) -> list[int]:
    """Sorted block indices to keep for pruning: None = all, an int = the first N, or explicit indices.

    Examples:
        >>> select_blocks(5, 2, "double"), select_blocks(5, [4, 0], "double")
        ([0, 1], [0, 4])
    """
    if keep is None:
        return list(range(n))
    idx = list(range(keep)) if isinstance(keep, int) else [int(i) for i in keep]
    if not idx or any(i < 0 or i >= n for i in idx) or len(set(idx)) != len(idx):
        raise ValueError(f"keep_{what}={keep!r} must select distinct blocks among the model's {n} {what} blocks.")
    return sorted(idx)


class GenerativeBackbone(nn.Module, ABC):
    """Base class of NowWAM's generative backbones (see module docstring).

    Subclasses must set ``num_layers``, ``num_heads``, ``head_dim``,
    ``text_dim`` and ``state_dim`` and implement :meth:`_run` and :meth:`rope`.
    """

    num_layers: int
    num_heads: int
    head_dim: int
    text_dim: int
    state_dim: int | None
    #: short name used in configs and cache keys ("flux2", "zimage", ...)
    family: str = "generic"
    #: the authors' action-expert width for this family (FLUX.2-klein: 1024, Z-Image: 1280)
    default_expert_width: int = 1024

    # -- what differs per family (read by NowWAM.from_config and the policy folder's EncoderSpec through
    # BACKBONES, so that a new family is its class plus its registry entry, never a branch elsewhere) --------
    #: the ``tiny()`` keyword that sets the text-feature width (a tiny text encoder must fit it)
    tiny_text_dim_kwarg: str = "text_dim"
    #: RoPE slot layouts this family knows (``model.rope_slots``)
    rope_slot_layouts: tuple[str, ...] = ("sequence",)
    #: ``enable_thinking`` of the chat template the family's own pipeline renders around a prompt
    chat_template_thinking: bool = False

    @classmethod
    def pruning_kwargs(cls, cfg: Mapping[str, Any]) -> dict[str, Any]:
        """The keywords of :meth:`from_pretrained` that keep a subset of blocks, from a model config."""
        return {} if cfg.get("keep_layers") is None else {"keep_layers": cfg.get("keep_layers")}

    @classmethod
    def rope_slot_kwargs(cls, rope_slots: str) -> dict[str, Any]:
        """Build keywords for ``rope_slots`` (a layout this family lacks is refused, naming it and the family)."""
        if rope_slots not in cls.rope_slot_layouts:
            raise ValueError(f"model.rope_slots={rope_slots!r} is not defined for {cls.family!r}; it takes "
                             f"{' or '.join(map(repr, cls.rope_slot_layouts))}.")
        return {}

    def apply_rope_slots(self, rope_slots: str) -> None:
        """Set ``rope_slots`` after building, for a family whose loader takes no such keyword (default: nothing)."""

    @classmethod
    def latent_encoder_class(cls) -> type:
        """The image (VAE) encoder class of this family's latent space."""
        raise NotImplementedError(f"backbone family {cls.family!r} names no latent (VAE) encoder class; "
                                  "set latent_encoder_class() on its backbone class")

    def _init_state_projection(self, state_dim: int | None) -> None:
        self.state_dim = state_dim
        self.state_proj = nn.Linear(state_dim, self.text_dim) if state_dim else None

    # -- to implement -----------------------------------------------------------
    @abstractmethod
    def _run(
        self,
        latent: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        sigma: torch.Tensor,
        target: torch.Tensor | None,
        recorder: KVRecorder,
        compute_velocity: bool,
    ) -> tuple[torch.Tensor | None, torch.Tensor, int]:
        """Run the wrapped model.

        Returns the velocity (``noise - x`` of the denoised stream, in latent
        layout, or None when not requested), the context mask ``bool [B, S_ctx]``
        and the number of text positions; per-layer keys/values go to
        ``recorder`` and are sliced to the context by the base class.
        """

    @abstractmethod
    def rope(self, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone RoPE (cos, sin) for ``position_ids`` of the backbone's id layout."""

    @abstractmethod
    def action_position_ids(self, chunk: int, offset: int, device=None) -> torch.Tensor:
        """Position ids of ``chunk`` action tokens placed after ``offset`` text positions."""

    # -- shared -------------------------------------------------------------------
    def forward(
        self,
        latent: torch.Tensor,
        text_embeds: torch.Tensor,
        text_mask: torch.Tensor,
        sigma: torch.Tensor,
        state: torch.Tensor | None = None,
        *,
        target_latent: torch.Tensor | None = None,
        compute_velocity: bool = True,
        debug: bool = False,
    ) -> BackboneOutput:
        """Denoise and record the per-layer context.

        Args:
            latent: current-observation latent ``[B, C, H, W]``. In NowWAM mode
                this is the (noisy) stream being denoised; with ``target_latent``
                it is the clean conditioning stream.
            text_embeds: ``[B, L, text_dim]`` text-encoder features.
            text_mask: ``bool [B, L]`` valid text tokens (right padding).
            sigma: ``[B]`` noise level of the denoised stream, in ``[0, 1]``.
            state: optional proprio ``[B, state_dim]``, inserted as one token
                after the valid text tokens.
            target_latent: optional separate noisy target stream (ImageWAM-style
                ablations). It is denoised instead of ``latent``, and neither
                the text nor the current image nor the actions attend to it.
            compute_velocity: skip the output head (policy inference).
            debug: also record queries and attention outputs.
        """
        self._check_inputs(latent, text_embeds, text_mask, sigma, state, target_latent)
        text_mask = text_mask.to(torch.bool)
        state_token = None
        if state is not None:
            if self.state_proj is None:
                raise ValueError(f"{type(self).__name__} was built with state_dim=None but got a state input.")
            state_token = self.state_proj(state.to(self.state_proj.weight.dtype))
        elif self.state_proj is not None:
            raise ValueError(
                f"{type(self).__name__} expects a proprio state of dim {self.state_dim}; got state=None."
            )
        text, text_mask = insert_state_token(text_embeds, text_mask, state_token)
        recorder = KVRecorder(debug=debug)
        velocity, context_mask, text_length = self._run(
            latent, text, text_mask, sigma, target_latent, recorder, compute_velocity
        )
        records = recorder.layers()
        if len(records) != self.num_layers:
            raise RuntimeError(f"expected {self.num_layers} recorded layers, got {len(records)}")
        n_ctx = context_mask.shape[1]
        context = [(r.key[:, :n_ctx], r.value[:, :n_ctx]) for r in records]
        return BackboneOutput(velocity, context, context_mask, text_length, records)

    def _check_inputs(self, latent, text_embeds, text_mask, sigma, state, target_latent) -> None:
        name = type(self).__name__
        if latent.ndim != 4:
            raise ValueError(f"{name}: latent must be [B, C, H, W], got shape {tuple(latent.shape)}.")
        b = latent.shape[0]
        if text_embeds.ndim != 3 or text_embeds.shape[0] != b or text_embeds.shape[-1] != self.text_dim:
            raise ValueError(
                f"{name}: text_embeds must be [B={b}, L, {self.text_dim}], got {tuple(text_embeds.shape)}."
            )
        if text_mask.shape != text_embeds.shape[:2]:
            raise ValueError(
                f"{name}: text_mask shape {tuple(text_mask.shape)} != text_embeds[:2] {tuple(text_embeds.shape[:2])}."
            )
        if text_mask.dtype != torch.bool:
            raise TypeError(f"{name}: text_mask must be bool, got {text_mask.dtype}.")
        if text_mask.shape[1] == 0:
            raise ValueError(f"{name}: every sample needs at least one valid text token (text_mask has length 0).")
        if sigma.shape != (b,):
            raise ValueError(f"{name}: sigma must have shape [{b}], got {tuple(sigma.shape)}.")
        if state is not None and state.shape != (b, self.state_dim):
            raise ValueError(f"{name}: state must be [{b}, {self.state_dim}], got {tuple(state.shape)}.")
        if target_latent is not None and target_latent.shape != latent.shape:
            raise ValueError(
                f"{name}: target_latent shape {tuple(target_latent.shape)} != latent shape {tuple(latent.shape)}."
            )
        if value_checks_enabled():
            self.check_values(latent, text_embeds, text_mask, sigma, state, target_latent)

    def check_values(self, latent, text_embeds, text_mask, sigma=None, state=None, target_latent=None) -> None:
        """The data-dependent input checks (finite values, a valid first text token).

        They sync with the device, so :meth:`forward` skips them while
        ``torch.compile`` traces; compiled callers run them here, outside the
        graph (see :mod:`nowwam.modules.checks`).
        """
        name = type(self).__name__
        if text_mask.numel() and not bool(text_mask[:, 0].all()):
            raise ValueError(f"{name}: every sample needs at least one valid text token (text_mask[:, 0] False).")
        for key, t in (("latent", latent), ("text_embeds", text_embeds), ("sigma", sigma), ("state", state),
                       ("target_latent", target_latent)):
            if t is not None and t.numel() and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: {key} contains NaN or inf values.")
