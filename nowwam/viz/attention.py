"""Attention maps of a NowWAM policy over the current image's tokens.

Two kinds of map, both over the backbone's image-token grid (the latent's
``h x w``, e.g. 14 x 28 for two 224 px cameras side by side):

* **expert**: where the action expert's tokens look. At every expert layer the
  action queries attend to ``[text + state | image | actions]``; the map is the
  attention probability each image token receives, averaged over the action
  queries (and over the denoising passes of a flow head).
* **backbone**: the generative backbone's own text -> image attention, averaged
  over the valid text (+ state) queries, the comparison the paper draws.

:class:`AttentionRecorder` is a context manager: while it is open, it observes
the ``q`` / ``k`` of each attention call and recomputes
``softmax(q k^T / sqrt(d) + mask)`` beside the fused SDPA call, whose output
stays the value the model uses -- actions are bit-identical with maps on, and
with the recorder closed nothing at all is added to the forward pass.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from nowwam.modules.action_expert import ATTENTION_OBSERVERS

__all__ = ["AttentionMaps", "AttentionRecorder", "attention_probabilities", "token_grid"]


def attention_probabilities(query: torch.Tensor, key: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``softmax(q k^T / sqrt(d) + mask)`` in float32, ``[B, H, S_q, S_k]`` from ``[B, S, H, D]`` inputs.

    ``mask`` is boolean and broadcastable to ``[B, H, S_q, S_k]`` (True = may attend),
    as given to :func:`torch.nn.functional.scaled_dot_product_attention`.

    Examples:
        >>> q, k = torch.randn(1, 2, 1, 4), torch.randn(1, 3, 1, 4)
        >>> p = attention_probabilities(q, k, torch.tensor([True, True, False])[None, None, None])
        >>> p.shape, p[..., 2].abs().max().item(), torch.allclose(p.sum(-1), torch.ones(1, 1, 2))
        (torch.Size([1, 1, 2, 3]), 0.0, True)
    """
    q = query.float().transpose(1, 2)
    k = key.float().transpose(1, 2)
    logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if mask is not None:
        logits = logits.masked_fill(~mask.bool(), float("-inf"))
    return logits.softmax(dim=-1)


def token_grid(latent_hw: tuple[int, int], n_tokens: int) -> tuple[int, int]:
    """The image-token grid of a ``latent_hw`` latent that the backbone turned into ``n_tokens`` tokens.

    FLUX.2 latents arrive pre-patchified (one token per latent pixel); Z-Image
    patchifies 2x2 inside the model. The patch side is what makes the counts agree.

    Examples:
        >>> token_grid((14, 28), 392), token_grid((4, 8), 8)
        ((14, 28), (2, 4))
    """
    h, w = latent_hw
    patch = round(math.sqrt(h * w / max(n_tokens, 1)))
    if patch < 1 or h % patch or w % patch or (h // patch) * (w // patch) != n_tokens:
        raise RuntimeError(f"AttentionRecorder: {n_tokens} image tokens do not tile a {h}x{w} latent in square patches.")
    return h // patch, w // patch


@dataclass
class AttentionMaps:
    """Recorded maps of one policy call.

    Attributes:
        expert: ``[B, L, H, h, w]`` attention of the action tokens to each image
            token (mean over action queries and denoising passes); at every
            ``(b, layer, head)`` it sums to ``expert_mass``.
        expert_mass: ``[B, L, H]`` the attention probability the action tokens
            put on the image tokens in total (the rest goes to text/state and
            to the actions themselves).
        backbone: ``[B, L_bb, H_bb, h, w]`` backbone text -> image attention
            (mean over valid text queries), or None if not recorded.
        backbone_mass: ``[B, L_bb, H_bb]`` its total on the image tokens.
        grid: the image-token grid ``(h, w)``, from the latent's shape.
    """

    expert: torch.Tensor
    expert_mass: torch.Tensor
    backbone: torch.Tensor | None
    backbone_mass: torch.Tensor | None
    grid: tuple[int, int]

    def select(self, which: str = "expert", layers: Sequence[int] | None = None, head: int | None = None,
               normalize: bool = True) -> torch.Tensor:
        """One ``[B, h, w]`` map: mean over ``layers`` (None: all) and over heads unless ``head`` is given.

        ``normalize=True`` divides by the map's own total so it is a
        probability distribution over the image tokens; otherwise it keeps the
        attention mass (summing to the mean of the selected ``*_mass``).
        """
        if which not in ("expert", "backbone"):
            raise ValueError(f"AttentionMaps.select: which must be 'expert' or 'backbone', got {which!r}.")
        maps = self.expert if which == "expert" else self.backbone
        if maps is None:
            raise ValueError("AttentionMaps: the backbone's attention was not recorded (AttentionRecorder(backbone=False)).")
        n_layers, n_heads = maps.shape[1], maps.shape[2]
        index = list(range(n_layers)) if layers is None else [int(i) for i in layers]
        bad = [i for i in index if not -n_layers <= i < n_layers]
        if not index or bad:
            raise ValueError(f"AttentionMaps.select: layers {list(layers or [])} out of range for {n_layers} {which} layers.")
        maps = maps[:, index]
        if head is not None:
            if not -n_heads <= head < n_heads:
                raise ValueError(f"AttentionMaps.select: head {head} out of range for {n_heads} heads.")
            maps = maps[:, :, head : head + 1]
        out = maps.mean(dim=(1, 2))
        if normalize:
            out = out / out.flatten(1).sum(-1).clamp_min(1e-12)[:, None, None]
        return out


class AttentionRecorder:
    """Context manager that records :class:`AttentionMaps` of the NowWAM calls made inside it.

    Args:
        model: the :class:`~nowwam.modules.NowWAM` whose attention to record.
        backbone: also record the backbone's text -> image attention (asks the
            backbone for its queries with ``debug=True``, which only keeps
            references to tensors it computes anyway).

    After the block, :meth:`maps` returns the maps of the (last) backbone
    pass and the expert passes that followed it.

    Examples:
        >>> from nowwam.modules import NowWAM
        >>> model = NowWAM.tiny()
        >>> lat, txt = torch.randn(2, 128, 2, 4), torch.randn(2, 6, 48)
        >>> mask, state = torch.ones(2, 6, dtype=torch.bool), torch.randn(2, 8)
        >>> with AttentionRecorder(model) as rec:
        ...     chunk = model.act(lat, txt, mask, state)
        >>> maps = rec.maps()
        >>> maps.grid, tuple(maps.expert.shape), tuple(maps.backbone.shape)
        ((2, 4), (2, 4, 2, 2, 4), (2, 4, 2, 2, 4))
        >>> bool(torch.allclose(maps.select().sum((-2, -1)), torch.ones(2)))
        True
    """

    def __init__(self, model, *, backbone: bool = True) -> None:
        self.model = model
        self.record_backbone = backbone
        self._handles: list = []
        self._reset()

    def _reset(self) -> None:
        self._expert_calls: list[torch.Tensor] = []  # per call: [B, H, S_k] mean over action queries
        self._context: dict | None = None

    # -- hooks ------------------------------------------------------------------------
    def _before_backbone(self, module, args, kwargs):
        if self.record_backbone:
            kwargs = {**kwargs, "debug": True}
        return args, kwargs

    def _after_backbone(self, module, args, kwargs, output):
        latent = args[0] if args else kwargs["latent"]
        n_img = int(output.context_mask.shape[1]) - int(output.text_length)
        h, w = token_grid(tuple(latent.shape[-2:]), n_img)
        self._expert_calls = []  # a new context: the expert passes that follow read it
        self._context = {"grid": (h, w), "text_length": int(output.text_length), "backbone": None}
        if self.record_backbone:
            self._context["backbone"] = self._backbone_maps(output, h * w)

    @staticmethod
    @torch.no_grad()
    def _backbone_maps(output, n_img: int) -> tuple[torch.Tensor, torch.Tensor]:
        n_txt = output.text_length
        key_ok = output.context_mask  # padded text keys are hidden, as in the backbone's own mask
        text_ok = key_ok[:, :n_txt]  # valid text (+ state) queries
        maps = []
        for record in output.records:
            # text never attends to a target stream (ablations), so the context keys are all it sees
            keys = record.key[:, : key_ok.shape[1]]
            probs = attention_probabilities(record.query[:, :n_txt], keys, key_ok[:, None, None, :])
            weights = text_ok[:, None, :, None].float()  # average over the valid text queries only
            mean = (probs * weights).sum(2) / weights.sum(2).clamp_min(1.0)  # [B, H, S_k]
            maps.append(mean[..., n_txt : n_txt + n_img])
        stacked = torch.stack(maps, dim=1)  # [B, L, H, n_img]
        return stacked, stacked.sum(-1)

    @torch.no_grad()  # maps are read-outs: never part of a graph, even if recorded during training
    def _observe(self, query, key, mask) -> None:
        probs = attention_probabilities(query, key, mask)  # [B, H, S_act, S_k]
        self._expert_calls.append(probs.mean(dim=2))

    # -- context manager ---------------------------------------------------------------
    def __enter__(self) -> "AttentionRecorder":
        self._reset()
        bb = self.model.backbone
        self._handles = [
            bb.register_forward_pre_hook(self._before_backbone, with_kwargs=True),
            bb.register_forward_hook(self._after_backbone, with_kwargs=True),
        ]
        ATTENTION_OBSERVERS.append(self._observe)
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []
        ATTENTION_OBSERVERS.remove(self._observe)

    # -- results -------------------------------------------------------------------------
    def maps(self) -> AttentionMaps:
        """The maps of the last recorded policy call."""
        if self._context is None or not self._expert_calls:
            raise RuntimeError("AttentionRecorder: no NowWAM backbone + action-expert pass was recorded inside the block.")
        n_layers = len(self.model.expert.blocks)
        if len(self._expert_calls) % n_layers:
            raise RuntimeError(
                f"AttentionRecorder: {len(self._expert_calls)} expert attention calls is not a multiple of the "
                f"expert's {n_layers} layers."
            )
        ctx = self._context
        h, w = ctx["grid"]
        n_img, start = h * w, ctx["text_length"]
        calls = torch.stack(self._expert_calls)  # [passes * L, B, H, S_k]
        calls = calls.unflatten(0, (-1, n_layers)).mean(0)  # mean over denoising passes -> [L, B, H, S_k]
        expert = calls[..., start : start + n_img].transpose(0, 1)  # [B, L, H, n_img]
        backbone, backbone_mass = ctx["backbone"] if ctx["backbone"] is not None else (None, None)
        return AttentionMaps(
            expert=expert.unflatten(-1, (h, w)).cpu(),
            expert_mass=expert.sum(-1).cpu(),
            backbone=None if backbone is None else backbone.unflatten(-1, (h, w)).cpu(),
            backbone_mass=None if backbone_mass is None else backbone_mass.cpu(),
            grid=(h, w),
        )
