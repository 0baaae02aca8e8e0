"""FLUX.2 (klein) as a NowWAM backbone.

diffusers' :class:`~diffusers.Flux2Transformer2DModel` is used unchanged: the
wrapper only installs recording attention processors, passes the text-padding
mask (and, for the target-stream ablations, the stream mask) through
``joint_attention_kwargs``, and converts between image latents ``[B, C, H, W]``
and the model's token sequence.
"""
from __future__ import annotations

import logging
import os
from typing import Sequence

import torch
from diffusers import Flux2Transformer2DModel
from torch import nn

from nowwam.modules.backbones.base import GenerativeBackbone, select_blocks
from nowwam.modules.backbones.pruned_load import HUB_KWARGS, load_pruned_transformer, resolve_model_folder, weight_files
from nowwam.modules.backbones.recording import (
    KVRecorder,
    RecordingFlux2AttnProcessor,
    RecordingFlux2ParallelSelfAttnProcessor,
)
from nowwam.renamed import renamed_value

__all__ = ["Flux2Backbone", "prune_flux2", "TINY_FLUX2_CONFIG"]

logger = logging.getLogger(__name__)

#: A few-kilobyte FLUX.2-shaped config for tests and CPU runs (same classes and
#: code paths as klein-4B: double + single blocks, 4-axis RoPE, 128 latent channels).
TINY_FLUX2_CONFIG = dict(
    patch_size=1,
    in_channels=128,
    num_layers=2,
    num_single_layers=2,
    attention_head_dim=16,
    num_attention_heads=2,
    joint_attention_dim=48,
    timestep_guidance_channels=32,
    mlp_ratio=2.0,
    axes_dims_rope=(4, 4, 4, 4),
    rope_theta=2000,
    guidance_embeds=False,
)

# Image tokens of the conditioning (current) stream in the target-stream
# ablations sit at a different time coordinate, as FLUX.2 does for edit references.
_CONDITION_T = 10
# The authors' action tokens: time slot 2, the chunk index on the H axis.
_ACTION_T = 2

#: ``rope_slots`` values: "sequence" puts the current image at T = 0 and the
#: actions after the text on the L axis; "edit_reference" (NowWAM's, FLUX.2 only) puts the current image at
#: T = 10 (FLUX.2's edit-reference slot) and action k at (T=2, H=k, W=0, L=0); "table_end" (the
#: authors' Z-Image layout, Z-Image only) puts the current image right after the raw caption and the
#: actions at the end of the RoPE table's sequence axis (see ``ZImageBackbone``).
ROPE_SLOTS = ("sequence", "edit_reference", "table_end")
#: the values a FLUX.2 backbone takes
FLUX2_ROPE_SLOTS = ("sequence", "edit_reference")
#: Old ``rope_slots`` names, still accepted (with a warning).
RENAMED_ROPE_SLOTS = {"authors": "edit_reference"}


def prune_flux2(
    model: Flux2Transformer2DModel,
    keep_double: int | Sequence[int] | None = None,
    keep_single: int | Sequence[int] | None = None,
) -> Flux2Transformer2DModel:
    """Keep a subset of blocks in place (an int keeps the first N).

    The config is updated so that ``save_pretrained`` / ``from_pretrained``
    round-trip the pruned model.

    Examples:
        >>> m = Flux2Transformer2DModel(**TINY_FLUX2_CONFIG)
        >>> m = prune_flux2(m, keep_double=1, keep_single=[1])
        >>> len(m.transformer_blocks), len(m.single_transformer_blocks), m.config.num_single_layers
        (1, 1, 1)
    """
    d = select_blocks(len(model.transformer_blocks), keep_double, "double")
    s = select_blocks(len(model.single_transformer_blocks), keep_single, "single")
    model.transformer_blocks = nn.ModuleList([model.transformer_blocks[i] for i in d])
    model.single_transformer_blocks = nn.ModuleList([model.single_transformer_blocks[i] for i in s])
    model.register_to_config(num_layers=len(d), num_single_layers=len(s))
    return model


class Flux2Backbone(GenerativeBackbone):
    """FLUX.2 transformer with per-layer K/V recording.

    Args:
        transformer: a :class:`~diffusers.Flux2Transformer2DModel`.
        state_dim: proprio size (8 on LIBERO); None disables the state token.
        rope_slots: ``"sequence"`` or ``"edit_reference"`` (see :data:`ROPE_SLOTS`;
            the old name ``"authors"`` is accepted).

    Examples:
        >>> bb = Flux2Backbone.tiny(state_dim=8)
        >>> lat = torch.randn(2, 128, 2, 4)
        >>> txt, m = torch.randn(2, 5, 48), torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]]).bool()
        >>> out = bb(lat, txt, m, sigma=torch.rand(2), state=torch.randn(2, 8))
        >>> out.velocity.shape, len(out.context), out.context[0][0].shape, out.context_mask.sum(-1).tolist()
        (torch.Size([2, 128, 2, 4]), 4, torch.Size([2, 14, 2, 16]), [12, 14])
    """

    family = "flux2"
    tiny_text_dim_kwarg = "joint_attention_dim"
    rope_slot_layouts = FLUX2_ROPE_SLOTS

    @classmethod
    def pruning_kwargs(cls, cfg) -> dict:
        return {"keep_double": cfg.get("keep_double"), "keep_single": cfg.get("keep_single")}

    @classmethod
    def rope_slot_kwargs(cls, rope_slots: str) -> dict:
        # FLUX.2's own loader checks the layout (its names have moved, see nowwam.renamed)
        return {} if rope_slots == "sequence" else {"rope_slots": rope_slots}

    @classmethod
    def latent_encoder_class(cls) -> type:
        from nowwam.modules.encoders import Flux2LatentEncoder

        return Flux2LatentEncoder

    def __init__(self, transformer: Flux2Transformer2DModel, state_dim: int | None = 8,
                 rope_slots: str = "sequence") -> None:
        super().__init__()
        rope_slots = renamed_value(rope_slots, RENAMED_ROPE_SLOTS, "rope_slots")
        if rope_slots not in FLUX2_ROPE_SLOTS:
            raise ValueError(f"Flux2Backbone: rope_slots must be one of {FLUX2_ROPE_SLOTS}, got {rope_slots!r}.")
        self.rope_slots = rope_slots
        if not isinstance(transformer, Flux2Transformer2DModel):
            raise TypeError(f"Flux2Backbone wraps a diffusers Flux2Transformer2DModel, got {type(transformer).__name__}.")
        self.transformer = transformer
        cfg = transformer.config
        if cfg.patch_size != 1:
            raise ValueError(f"Flux2Backbone expects patch_size=1 (pre-patchified latents), got {cfg.patch_size}.")
        self.num_heads = cfg.num_attention_heads
        self.head_dim = cfg.attention_head_dim
        self.text_dim = cfg.joint_attention_dim
        self.latent_channels = cfg.in_channels
        self.install_recording_processors()
        self._init_state_projection(state_dim)

    @property
    def num_layers(self) -> int:  # type: ignore[override]
        return len(self.transformer.transformer_blocks) + len(self.transformer.single_transformer_blocks)

    # -- construction -------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls,
        path_or_id: str | os.PathLike,
        *,
        subfolder: str | None = "transformer",
        keep_double: int | Sequence[int] | None = None,
        keep_single: int | Sequence[int] | None = None,
        state_dim: int | None = 8,
        torch_dtype: torch.dtype | None = None,
        rope_slots: str = "sequence",
        low_memory: bool = True,
        **kwargs,
    ) -> "Flux2Backbone":
        """Load a diffusers FLUX.2 transformer (local folder or hub id), pruned, in ``torch_dtype`` (None: fp32).

        ``subfolder`` defaults to the pipeline layout (``<repo>/transformer``);
        pass ``None`` for a folder written by ``Flux2Transformer2DModel.save_pretrained``.
        The authors keep ``keep_double=5, keep_single=10`` of klein-4B.

        ``low_memory=True`` (default) builds the pruned model on the meta device
        and streams only the kept blocks' tensors from the safetensors files,
        cast to ``torch_dtype`` one at a time
        (:func:`~nowwam.modules.backbones.pruned_load.load_pruned_transformer`):
        the peak is the kept model, not the full fp32 one. ``False`` (or a
        checkpoint without safetensors, or diffusers-only ``kwargs`` such as
        ``variant``) loads the full model with diffusers, then prunes; both give
        the same tensors.
        """
        if subfolder is not None and os.path.isdir(path_or_id) and not os.path.isdir(os.path.join(path_or_id, subfolder)):
            subfolder = None  # a bare model folder
        if low_memory and set(kwargs) <= HUB_KWARGS:
            folder = resolve_model_folder(path_or_id, subfolder, hub_kwargs=kwargs)
            if weight_files(folder) is not None:
                cfg = Flux2Transformer2DModel.load_config(str(folder))
                d = select_blocks(cfg["num_layers"], keep_double, "double")
                s = select_blocks(cfg["num_single_layers"], keep_single, "single")
                model = load_pruned_transformer(
                    Flux2Transformer2DModel, folder, torch_dtype=torch_dtype,
                    config_overrides={"num_layers": len(d), "num_single_layers": len(s)},
                    keep={"transformer_blocks": d, "single_transformer_blocks": s}, name_or_path=path_or_id)
                return cls(model, state_dim=state_dim, rope_slots=rope_slots)
            logger.info("%s has no safetensors weights: loading the full model, then pruning", folder)
        model = Flux2Transformer2DModel.from_pretrained(path_or_id, subfolder=subfolder, torch_dtype=torch_dtype, **kwargs)
        return cls(prune_flux2(model, keep_double, keep_single), state_dim=state_dim, rope_slots=rope_slots)

    @classmethod
    def tiny(cls, state_dim: int | None = 8, rope_slots: str = "sequence", **overrides) -> "Flux2Backbone":
        """A randomly initialised tiny FLUX.2 (see :data:`TINY_FLUX2_CONFIG`)."""
        return cls(Flux2Transformer2DModel(**{**TINY_FLUX2_CONFIG, **overrides}), state_dim=state_dim,
                   rope_slots=rope_slots)

    def install_recording_processors(self) -> None:
        """Replace every attention processor with its recording twin."""
        procs = {}
        n_double = len(self.transformer.transformer_blocks)
        for name in self.transformer.attn_processors:
            # names look like "transformer_blocks.3.attn.processor"
            group, index = name.split(".")[:2]
            if group == "transformer_blocks":
                procs[name] = RecordingFlux2AttnProcessor(int(index))
            elif group == "single_transformer_blocks":
                procs[name] = RecordingFlux2ParallelSelfAttnProcessor(n_double + int(index))
            else:
                raise RuntimeError(f"unexpected attention module {name!r} in Flux2Transformer2DModel")
        self.transformer.set_attn_processor(procs)

    def save_pretrained(self, path: str | os.PathLike, **kwargs) -> None:
        """Save the (pruned) transformer in diffusers format (the state projection lives in the policy checkpoint)."""
        self.transformer.save_pretrained(path, **kwargs)

    # -- ids / rope -----------------------------------------------------------------
    @staticmethod
    def image_ids(height: int, width: int, t: int = 0, device=None) -> torch.Tensor:
        """FLUX.2 4-axis ``(T, H, W, L)`` ids of an ``height x width`` token grid."""
        h, w = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
        ids = torch.zeros(height * width, 4, dtype=torch.long, device=device)
        ids[:, 0] = t
        ids[:, 1] = h.flatten()
        ids[:, 2] = w.flatten()
        return ids

    @staticmethod
    def text_ids(length: int, device=None) -> torch.Tensor:
        ids = torch.zeros(length, 4, dtype=torch.long, device=device)
        ids[:, 3] = torch.arange(length, device=device)
        return ids

    def action_position_ids(self, chunk: int, offset: int, device=None) -> torch.Tensor:
        if self.rope_slots == "edit_reference":
            ids = torch.zeros(chunk, 4, dtype=torch.long, device=device)
            ids[:, 0] = _ACTION_T
            ids[:, 1] = torch.arange(chunk, device=device)
            return ids
        # actions continue the text's sequence axis, after the text and state positions
        return self.text_ids(offset + chunk, device=device)[offset:]

    def rope(self, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.transformer.pos_embed(position_ids)

    # -- forward ---------------------------------------------------------------------
    def _run(self, latent, text, text_mask, sigma, target, recorder: KVRecorder, compute_velocity: bool):
        b, c, h, w = latent.shape
        if c != self.latent_channels:
            raise ValueError(f"Flux2Backbone: latent has {c} channels, the model expects {self.latent_channels}.")
        dtype = self.transformer.x_embedder.weight.dtype
        device = latent.device
        tokens = latent.flatten(2).transpose(1, 2)  # [B, HW, C]
        n_img = tokens.shape[1]
        n_txt = text.shape[1]
        if target is None:
            img_ids = self.image_ids(h, w, _CONDITION_T if self.rope_slots == "edit_reference" else 0, device=device)
            hidden = tokens
        else:
            img_ids = torch.cat([self.image_ids(h, w, _CONDITION_T, device), self.image_ids(h, w, 0, device)])
            hidden = torch.cat([tokens, target.flatten(2).transpose(1, 2)], dim=1)
        seq = n_txt + hidden.shape[1]
        ctx_len = n_txt + n_img
        key_ok = torch.cat([text_mask, torch.ones(b, seq - n_txt, dtype=torch.bool, device=device)], dim=1)
        if target is None:
            attn_mask = key_ok[:, None, None, :]  # [B, 1, 1, S]: hide padded text keys
        else:
            # text and current image must not see the target stream (it is a
            # future/past frame at train time and absent at inference)
            is_ctx = torch.arange(seq, device=device) < ctx_len
            allowed = is_ctx[None, :] | ~is_ctx[:, None]  # [S_q, S_k]
            attn_mask = (allowed[None] & key_ok[:, None, :])[:, None]  # [B, 1, S, S]
        out = self.transformer(
            hidden_states=hidden.to(dtype),
            encoder_hidden_states=text.to(dtype),
            timestep=sigma.to(dtype),
            img_ids=img_ids,
            txt_ids=self.text_ids(n_txt, device=device),
            joint_attention_kwargs={"attention_mask": attn_mask, "kv_recorder": recorder},
            return_dict=False,
        )[0]
        velocity = None
        if compute_velocity:
            stream = out if target is None else out[:, n_img:]
            velocity = stream.transpose(1, 2).reshape(b, c, h, w)
        return velocity, key_ok[:, :ctx_len], n_txt
