"""Attention processors that record each block's post-RoPE keys and values.

The action expert of NowWAM reads, at every layer, the keys and values that the
generative backbone computed for its text and image tokens. Rather than
forking the backbone, we install these processors with diffusers'
``set_attn_processor``: they run the exact same operations as the stock
processors (so the backbone output is bit-identical) and additionally hand
``(key, value)`` to a :class:`KVRecorder` passed through
``joint_attention_kwargs`` (FLUX.2) or through a :class:`RecorderSlot` the
processor holds (Z-Image, whose blocks do not forward extra attention kwargs).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from diffusers.models.attention_dispatch import dispatch_attention_fn
from diffusers.models.embeddings import apply_rotary_emb
from diffusers.models.transformers.transformer_flux2 import (
    Flux2AttnProcessor,
    Flux2ParallelSelfAttnProcessor,
    _get_qkv_projections,
)
from diffusers.models.transformers.transformer_z_image import ZSingleStreamAttnProcessor

from nowwam.modules.precision import attention, fp32_softmax_enabled

__all__ = [
    "KVRecorder",
    "LayerRecord",
    "RecordingFlux2AttnProcessor",
    "RecordingFlux2ParallelSelfAttnProcessor",
    "RecorderSlot",
    "RecordingZImageAttnProcessor",
]


@dataclass
class LayerRecord:
    """What one attention layer saw: keys/values ``[B, S, H, D]`` (post-RoPE).

    ``query`` and ``output`` (attention output before the out-projection,
    ``[B, S, H, D]``) are only filled when the recorder was created with
    ``debug=True``; tests use them to check the mixed-attention decomposition.
    """

    key: torch.Tensor
    value: torch.Tensor
    query: torch.Tensor | None = None
    output: torch.Tensor | None = None


class KVRecorder:
    """Collects one :class:`LayerRecord` per attention layer, in call order.

    A processor records under its own ``layer_index``; a second call with the
    same index during one pass (gradient-checkpoint recomputation) is ignored,
    so the records kept are those of the original forward, which carry the
    autograd graph.

    A plain class on purpose, not a dataclass: FSDP2's forward hooks rebuild
    dataclass arguments field by field (``dataclasses.replace``), which would
    hand every sharded block its own copy and lose the records.
    """

    def __init__(self, debug: bool = False, records: dict[int, LayerRecord] | None = None) -> None:
        self.debug = debug
        self.records: dict[int, LayerRecord] = {} if records is None else records

    def __repr__(self) -> str:
        return f"KVRecorder(debug={self.debug}, layers={sorted(self.records)})"

    def record(self, layer_index: int, query, key, value, output) -> None:
        if layer_index in self.records:
            return
        self.records[layer_index] = LayerRecord(
            key=key,
            value=value,
            query=query if self.debug else None,
            output=output if self.debug else None,
        )

    def layers(self) -> list[LayerRecord]:
        """Records sorted by layer index; raises if a layer did not report."""
        n = len(self.records)
        missing = [i for i in range(n) if i not in self.records]
        if missing:
            raise RuntimeError(f"KVRecorder: layers {missing} did not record keys/values.")
        return [self.records[i] for i in range(n)]


def _attend(processor, query, key, value, attention_mask, **kwargs) -> torch.Tensor:
    """``dispatch_attention_fn`` on ``[B, S, H, D]``; inside :func:`~nowwam.modules.precision.fp32_softmax`
    the scores and softmax run in fp32 instead (the authors' explicit attention)."""
    if fp32_softmax_enabled():
        mask = attention_mask
        if mask is not None and mask.ndim == 2:
            mask = mask[:, None, None, :]
        out = attention(query.transpose(1, 2), key.transpose(1, 2), value.transpose(1, 2), mask)
        return out.transpose(1, 2)
    return dispatch_attention_fn(query, key, value, attn_mask=attention_mask, backend=processor._attention_backend,
                                 parallel_config=processor._parallel_config, **kwargs)


class RecordingFlux2AttnProcessor(Flux2AttnProcessor):
    """Double-stream FLUX.2 processor that records ``[text | image]`` keys/values.

    The computation mirrors :class:`diffusers.models.transformers.transformer_flux2.Flux2AttnProcessor`
    line for line; only the ``recorder.record`` call is added.
    """

    def __init__(self, layer_index: int) -> None:
        super().__init__()
        self.layer_index = layer_index

    def __call__(
        self,
        attn,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        image_rotary_emb: tuple[torch.Tensor, torch.Tensor] | None = None,
        kv_recorder: KVRecorder | None = None,
    ):
        query, key, value, encoder_query, encoder_key, encoder_value = _get_qkv_projections(
            attn, hidden_states, encoder_hidden_states
        )
        query = query.unflatten(-1, (-1, attn.head_dim))
        key = key.unflatten(-1, (-1, attn.head_dim))
        value = value.unflatten(-1, (-1, attn.head_dim))
        query = attn.norm_q(query)
        key = attn.norm_k(key)
        if attn.added_kv_proj_dim is not None:
            encoder_query = attn.norm_added_q(encoder_query.unflatten(-1, (-1, attn.head_dim)))
            encoder_key = attn.norm_added_k(encoder_key.unflatten(-1, (-1, attn.head_dim)))
            encoder_value = encoder_value.unflatten(-1, (-1, attn.head_dim))
            query = torch.cat([encoder_query, query], dim=1)
            key = torch.cat([encoder_key, key], dim=1)
            value = torch.cat([encoder_value, value], dim=1)
        if image_rotary_emb is not None:
            query = apply_rotary_emb(query, image_rotary_emb, sequence_dim=1)
            key = apply_rotary_emb(key, image_rotary_emb, sequence_dim=1)
        out = _attend(self, query, key, value, attention_mask)
        if kv_recorder is not None:
            kv_recorder.record(self.layer_index, query, key, value, out)
        hidden_states = out.flatten(2, 3).to(query.dtype)
        if encoder_hidden_states is not None:
            encoder_hidden_states, hidden_states = hidden_states.split_with_sizes(
                [encoder_hidden_states.shape[1], hidden_states.shape[1] - encoder_hidden_states.shape[1]], dim=1
            )
            encoder_hidden_states = attn.to_add_out(encoder_hidden_states)
        hidden_states = attn.to_out[0](hidden_states)
        hidden_states = attn.to_out[1](hidden_states)
        if encoder_hidden_states is not None:
            return hidden_states, encoder_hidden_states
        return hidden_states


class RecordingFlux2ParallelSelfAttnProcessor(Flux2ParallelSelfAttnProcessor):
    """Single-stream FLUX.2 processor that records keys/values (mirrors the stock one)."""

    def __init__(self, layer_index: int) -> None:
        super().__init__()
        self.layer_index = layer_index

    def __call__(
        self,
        attn,
        hidden_states: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        image_rotary_emb: tuple[torch.Tensor, torch.Tensor] | None = None,
        kv_recorder: KVRecorder | None = None,
    ) -> torch.Tensor:
        hidden_states = attn.to_qkv_mlp_proj(hidden_states)
        qkv_dim = 3 * attn.inner_dim
        mlp_dim = attn.mlp_hidden_dim * attn.mlp_mult_factor
        local_qkv = hidden_states.shape[-1] * qkv_dim // (qkv_dim + mlp_dim)
        qkv, mlp_hidden_states = torch.split(hidden_states, [local_qkv, hidden_states.shape[-1] - local_qkv], dim=-1)
        query, key, value = qkv.chunk(3, dim=-1)
        query = attn.norm_q(query.unflatten(-1, (-1, attn.head_dim)))
        key = attn.norm_k(key.unflatten(-1, (-1, attn.head_dim)))
        value = value.unflatten(-1, (-1, attn.head_dim))
        if image_rotary_emb is not None:
            query = apply_rotary_emb(query, image_rotary_emb, sequence_dim=1)
            key = apply_rotary_emb(key, image_rotary_emb, sequence_dim=1)
        out = _attend(self, query, key, value, attention_mask)
        if kv_recorder is not None:
            kv_recorder.record(self.layer_index, query, key, value, out)
        hidden_states = out.flatten(2, 3).to(query.dtype)
        mlp_hidden_states = attn.mlp_act_fn(mlp_hidden_states)
        hidden_states = torch.cat([hidden_states, mlp_hidden_states], dim=-1)
        return attn.to_out(hidden_states)



class RecorderSlot:
    """Where a backbone puts the :class:`KVRecorder` of the pass in progress.

    Z-Image's transformer blocks call their attention with a fixed set of
    arguments, so a recorder cannot travel through attention kwargs. The
    backbone owns one slot, hands it to every recording processor, fills it
    for the duration of a pass and empties it afterwards (so a stock forward of
    the transformer, or a gradient-checkpoint recomputation during backward,
    records nothing).
    """

    def __init__(self) -> None:
        self.recorder: KVRecorder | None = None


class RecordingZImageAttnProcessor(ZSingleStreamAttnProcessor):
    """Z-Image single-stream processor that records post-RoPE keys/values.

    Mirrors :class:`diffusers.models.transformers.transformer_z_image.ZSingleStreamAttnProcessor`
    line for line; only the ``recorder.record`` call is added. The recorder is
    read from ``slot`` (see :class:`RecorderSlot`).
    """

    def __init__(self, layer_index: int, slot: RecorderSlot) -> None:
        super().__init__()
        self.layer_index = layer_index
        self.slot = slot

    def __call__(
        self,
        attn,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        freqs_cis: torch.Tensor | None = None,
    ) -> torch.Tensor:
        query = attn.to_q(hidden_states)
        key = attn.to_k(hidden_states)
        value = attn.to_v(hidden_states)

        query = query.unflatten(-1, (attn.heads, -1))
        key = key.unflatten(-1, (attn.heads, -1))
        value = value.unflatten(-1, (attn.heads, -1))

        if attn.norm_q is not None:
            query = attn.norm_q(query)
        if attn.norm_k is not None:
            key = attn.norm_k(key)

        def apply_rotary_emb(x_in: torch.Tensor, freqs_cis: torch.Tensor) -> torch.Tensor:
            with torch.amp.autocast("cuda", enabled=False):
                x = torch.view_as_complex(x_in.float().reshape(*x_in.shape[:-1], -1, 2))
                freqs_cis = freqs_cis.unsqueeze(2)
                x_out = torch.view_as_real(x * freqs_cis).flatten(3)
                return x_out.type_as(x_in)

        if freqs_cis is not None:
            query = apply_rotary_emb(query, freqs_cis)
            key = apply_rotary_emb(key, freqs_cis)

        dtype = query.dtype
        query, key = query.to(dtype), key.to(dtype)

        if attention_mask is not None and attention_mask.ndim == 2:
            attention_mask = attention_mask[:, None, None, :]

        out = _attend(self, query, key, value, attention_mask, dropout_p=0.0, is_causal=False)
        recorder = self.slot.recorder
        if recorder is not None:
            recorder.record(self.layer_index, query, key, value, out)

        hidden_states = out.flatten(2, 3)
        hidden_states = hidden_states.to(dtype)

        output = attn.to_out[0](hidden_states)
        if len(attn.to_out) > 1:  # dropout
            output = attn.to_out[1](output)

        return output
