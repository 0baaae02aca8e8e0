"""Attention processors that record each block's post-RoPE keys and values.

The action expert of NowWAM reads, at every layer, the keys and values that the
generative backbone computed for its text and image tokens. Rather than
forking the backbone, we install these processors with diffusers'
``set_attn_processor``: they run the exact same operations as the stock
processors (so the backbone output is bit-identical) and additionally hand
``(key, value)`` to a :class:`KVRecorder` passed through
``joint_attention_kwargs``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from diffusers.models.attention_dispatch import dispatch_attention_fn
from diffusers.models.embeddings import apply_rotary_emb
from diffusers.models.transformers.transformer_flux2 import (
    Flux2AttnProcessor,
    Flux2ParallelSelfAttnProcessor,
    _get_qkv_projections,
)

__all__ = [
    "KVRecorder",
    "LayerRecord",
    "RecordingFlux2AttnProcessor",
    "RecordingFlux2ParallelSelfAttnProcessor",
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


@dataclass
class KVRecorder:
    """Collects one :class:`LayerRecord` per attention layer, in call order.

    A processor records under its own ``layer_index``; a second call with the
    same index during one pass (gradient-checkpoint recomputation) is ignored,
    so the records kept are those of the original forward, which carry the
    autograd graph.
    """

    debug: bool = False
    records: dict[int, LayerRecord] = field(default_factory=dict)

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
        out = dispatch_attention_fn(
            query,
            key,
            value,
            attn_mask=attention_mask,
            backend=self._attention_backend,
            parallel_config=self._parallel_config,
        )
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
        out = dispatch_attention_fn(
            query,
            key,
            value,
            attn_mask=attention_mask,
            backend=self._attention_backend,
            parallel_config=self._parallel_config,
        )
        if kv_recorder is not None:
            kv_recorder.record(self.layer_index, query, key, value, out)
        hidden_states = out.flatten(2, 3).to(query.dtype)
        mlp_hidden_states = attn.mlp_act_fn(mlp_hidden_states)
        hidden_states = torch.cat([hidden_states, mlp_hidden_states], dim=-1)
        return attn.to_out(hidden_states)

