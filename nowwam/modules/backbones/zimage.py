"""Z-Image (single-stream text-to-image DiT) as a NowWAM backbone.

diffusers' :class:`~diffusers.ZImageTransformer2DModel` is used unchanged: its
own modules (patch embedder, timestep embedder, caption embedder, noise and
context refiners, main ``layers``, final layer, RoPE table) are called in the
order of its ``forward``, and recording processors are installed on the main
layers with ``Attention.set_processor`` (the model has no ``set_attn_processor``). The wrapper drives the modules itself
because the stock ``forward`` neither accepts an attention mask nor forwards
attention kwargs, and NowWAM needs both (text padding, target-stream isolation,
the K/V recorder).

Conventions converted here so callers see FLUX.2's (see ``docs/backbones.md``):

* time: Z-Image's ``t`` runs from noise (0) to data (1); ``ZImagePipeline``
  passes ``t = (1000 - timestep) / 1000 = 1 - sigma``. We do the same.
* sign: the model predicts ``latent - noise``; the pipeline negates it before
  the scheduler step. We return ``velocity = -output = noise - latent``.
* text: a batch of right-padded Qwen3 second-to-last hidden states
  (``cap_feat_dim``, 2560 for 6B) with a mask. The stock model takes a list of
  variable-length captions (the pipeline strips the tokenizer padding); we keep
  the batch padded and mask the padded keys in the context refiner and in the
  main layers, which is the same computation for the valid tokens.
* the 32-multiple padding: the stock model pads every caption and every image
  to a multiple of 32 tokens with learned pad tokens. Like the authors we strip
  it -- no pad tokens enter the sequence -- while keeping the stock position
  ids (the image sits at ``ceil32(text length) + 1`` on the sequence axis), so
  a batch whose text and image lengths are multiples of 32 gives the stock
  model's output; otherwise the only difference is the absent pad tokens.
"""
from __future__ import annotations

import os
from typing import Sequence

import torch
from diffusers import ZImageTransformer2DModel
from diffusers.models.attention_processor import Attention
from torch import nn

from nowwam.modules.backbones.base import GenerativeBackbone, select_blocks
from nowwam.modules.backbones.pruned_load import HUB_KWARGS, load_pruned_transformer, resolve_model_folder, weight_files
from nowwam.modules.backbones.recording import KVRecorder, RecorderSlot, RecordingZImageAttnProcessor
from nowwam.modules.checks import value_checks_enabled

__all__ = ["ZImageBackbone", "prune_zimage", "attention_modules", "TINY_ZIMAGE_CONFIG", "SEQ_MULTIPLE",
           "ZIMAGE_ROPE_SLOTS"]

#: the ``rope_slots`` values a Z-Image backbone takes (a subset of ``ROPE_SLOTS``)
ZIMAGE_ROPE_SLOTS = ("sequence", "table_end")

#: A tiny Z-Image-shaped config for tests and CPU runs: same classes and code
#: paths as Z-Image-6B (patch 2, 16 latent channels, 3-axis RoPE, refiners).
TINY_ZIMAGE_CONFIG = dict(
    all_patch_size=(2,),
    all_f_patch_size=(1,),
    in_channels=16,
    dim=64,
    n_layers=3,
    n_refiner_layers=1,
    n_heads=2,
    n_kv_heads=2,
    norm_eps=1e-5,
    qk_norm=True,
    cap_feat_dim=32,
    rope_theta=256.0,
    t_scale=1000.0,
    axes_dims=[8, 12, 12],
    axes_lens=[512, 64, 64],
)

#: Z-Image pads captions and images to multiples of this many tokens
#: (``SEQ_MULTI_OF`` in diffusers); the position ids keep that layout.
SEQ_MULTIPLE = 32
_PATCH = 2
_EMBED_KEY = f"{_PATCH}-1"  # all_x_embedder / all_final_layer key: patch 2, frame patch 1


def _ceil(n: int, multiple: int = SEQ_MULTIPLE) -> int:
    return -(-n // multiple) * multiple


def attention_modules(model: nn.Module) -> dict[str, Attention]:
    """Every diffusers ``Attention`` of ``model`` by qualified name.

    Examples:
        >>> sorted(attention_modules(ZImageTransformer2DModel(**TINY_ZIMAGE_CONFIG)))[:2]
        ['context_refiner.0.attention', 'layers.0.attention']
    """
    return {name: m for name, m in model.named_modules() if isinstance(m, Attention)}


def prune_zimage(model: ZImageTransformer2DModel, keep_layers: int | Sequence[int] | None = None) -> ZImageTransformer2DModel:
    """Keep a subset of the main ``layers`` in place (an int keeps the first N).

    The noise and context refiners are kept: they prepare the image and text
    tokens before joint attention. The config is updated (``n_layers``) so that
    ``save_pretrained`` / ``from_pretrained`` round-trip the pruned model.

    Examples:
        >>> m = prune_zimage(ZImageTransformer2DModel(**TINY_ZIMAGE_CONFIG), keep_layers=[0, 2])
        >>> len(m.layers), m.config.n_layers, [b.layer_id for b in m.layers]
        (2, 2, [0, 1])
    """
    if keep_layers is None:
        return model
    idx = select_blocks(len(model.layers), keep_layers, "layers")
    model.layers = nn.ModuleList([model.layers[i] for i in idx])
    for new_id, block in enumerate(model.layers):
        block.layer_id = new_id  # what a freshly loaded n_layers model would number them
    model.register_to_config(n_layers=len(idx))
    return model


class ZImageBackbone(GenerativeBackbone):
    """Z-Image transformer with per-layer K/V recording.

    The "layers" NowWAM pairs with the action expert are the main joint
    ``layers`` (30 in 6B); the refiners run before joint attention on image
    or text alone and are not recorded.

    Token order in the joint sequence is ``[text + state | current image |
    target image]`` (the stock model uses ``[image | caption]``; attention is
    order-free given the position ids, and this order makes the recorded K/V
    start with the context, as for FLUX.2). Position ids (3 axes: sequence,
    height, width): text ``(1 + j, 0, 0)``; current image ``(T, h, w)`` with
    ``T = ceil32(text length) + 1`` as in the stock model; target image
    ``(T + 1, h, w)``; action tokens ``(T + 2 + k, 0, 0)``.

    ``rope_slots="table_end"`` is the authors' layout (their public Z-Image
    inference code, ``nowwam/zimage.py`` of github.com/xmz111/NowWAM): the
    current image at ``T = L + 1`` for the ``L`` raw (unpadded-to-32) text
    positions, action ``k`` of a chunk of ``n`` at ``(axes_lens[0] - n - 1 + k, 0, 0)``
    (the end of the RoPE table's sequence axis), and the padded text *not*
    masked inside the context refiner (their refiner sees every caption
    position; the main layers still hide the padding).

    Args:
        transformer: a :class:`~diffusers.ZImageTransformer2DModel` with patch size 2.
        state_dim: proprio size (8 on LIBERO); None disables the state token.
        rope_slots: ``"sequence"`` (default) or ``"table_end"`` (see above).

    Examples:
        >>> bb = ZImageBackbone.tiny(state_dim=8)
        >>> lat = torch.randn(2, 16, 4, 8)
        >>> txt, m = torch.randn(2, 5, 32), torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]]).bool()
        >>> out = bb(lat, txt, m, sigma=torch.rand(2), state=torch.randn(2, 8))
        >>> out.velocity.shape, len(out.context), out.context[0][0].shape, out.context_mask.sum(-1).tolist()
        (torch.Size([2, 16, 4, 8]), 3, torch.Size([2, 14, 2, 32]), [12, 14])
        >>> bb.action_position_ids(3, out.text_length)[:, 0].tolist()  # T = ceil32(6) + 1 = 33
        [35, 36, 37]
        >>> authors = ZImageBackbone.tiny(rope_slots="table_end")  # axes_lens[0] = 512
        >>> authors.image_slot(6), authors.action_position_ids(3, 6)[:, 0].tolist()
        (7, [508, 509, 510])
    """

    family = "zimage"
    #: the authors' action-expert width for this family (30 heads x 128 come from the backbone)
    default_expert_width = 1280
    #: spatial patch size applied inside the wrapper: latents need even H and W
    patch_size = _PATCH
    tiny_text_dim_kwarg = "cap_feat_dim"
    rope_slot_layouts = ZIMAGE_ROPE_SLOTS
    #: diffusers' ZImagePipeline renders its chat template with enable_thinking=True
    chat_template_thinking = True

    @classmethod
    def rope_slot_kwargs(cls, rope_slots: str) -> dict:
        if rope_slots not in ZIMAGE_ROPE_SLOTS:
            raise ValueError(f"model.rope_slots={rope_slots!r} is not a Z-Image layout; it takes 'sequence' or "
                             "'table_end' (the authors').")
        return {}  # set after loading (apply_rope_slots): the loader's keywords belong to diffusers

    def apply_rope_slots(self, rope_slots: str) -> None:
        self.set_rope_slots(rope_slots)

    @classmethod
    def latent_encoder_class(cls) -> type:
        from nowwam.modules.encoders import ZImageLatentEncoder

        return ZImageLatentEncoder

    def __init__(self, transformer: ZImageTransformer2DModel, state_dim: int | None = 8,
                 rope_slots: str = "sequence") -> None:
        super().__init__()
        self.set_rope_slots(rope_slots)
        if not isinstance(transformer, ZImageTransformer2DModel):
            raise TypeError(f"ZImageBackbone wraps a diffusers ZImageTransformer2DModel, got {type(transformer).__name__}.")
        if _EMBED_KEY not in transformer.all_x_embedder:
            raise ValueError(
                f"ZImageBackbone needs patch_size=2, f_patch_size=1 ('{_EMBED_KEY}'); the model has "
                f"{sorted(transformer.all_x_embedder.keys())}."
            )
        self.transformer = transformer
        cfg = transformer.config
        self.num_heads = cfg.n_heads
        self.head_dim = cfg.dim // cfg.n_heads
        self.text_dim = cfg.cap_feat_dim
        self.latent_channels = cfg.in_channels
        self._slot = RecorderSlot()
        self.install_recording_processors()
        self._init_state_projection(state_dim)
        rope = transformer.rope_embedder
        if rope.freqs_cis is None:
            # diffusers builds this table lazily under `with torch.device("cpu")`, which torch.compile
            # cannot trace: build it now (it follows the inputs' device on the first call)
            rope.freqs_cis = rope.precompute_freqs_cis(rope.axes_dims, rope.axes_lens, theta=rope.theta)

    @property
    def num_layers(self) -> int:  # type: ignore[override]
        return len(self.transformer.layers)

    # -- construction -------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls,
        path_or_id: str | os.PathLike,
        *,
        subfolder: str | None = "transformer",
        keep_layers: int | Sequence[int] | None = None,
        state_dim: int | None = 8,
        torch_dtype: torch.dtype | None = None,
        low_memory: bool = True,
        **kwargs,
    ) -> "ZImageBackbone":
        """Load a diffusers Z-Image transformer (local folder or hub id), pruned, in ``torch_dtype`` (None: fp32).

        ``subfolder`` defaults to the pipeline layout (``<repo>/transformer``);
        a local folder without it is read as a bare model folder (as written by
        ``ZImageTransformer2DModel.save_pretrained`` or :meth:`save_pretrained`).
        ``low_memory`` as in :meth:`Flux2Backbone.from_pretrained
        <nowwam.modules.backbones.flux2.Flux2Backbone.from_pretrained>`: only
        the kept ``layers`` are read (the refiners are always kept).
        """
        if subfolder is not None and os.path.isdir(path_or_id) and not os.path.isdir(os.path.join(path_or_id, subfolder)):
            subfolder = None  # a bare model folder
        if low_memory and set(kwargs) <= HUB_KWARGS:
            folder = resolve_model_folder(path_or_id, subfolder, hub_kwargs=kwargs)
            if weight_files(folder) is not None:
                idx = select_blocks(ZImageTransformer2DModel.load_config(str(folder))["n_layers"], keep_layers, "layers")
                model = load_pruned_transformer(ZImageTransformer2DModel, folder, torch_dtype=torch_dtype,
                                                config_overrides={"n_layers": len(idx)}, keep={"layers": idx}, name_or_path=path_or_id)
                return cls(model, state_dim=state_dim)
        model = ZImageTransformer2DModel.from_pretrained(path_or_id, subfolder=subfolder, torch_dtype=torch_dtype, **kwargs)
        return cls(prune_zimage(model, keep_layers), state_dim=state_dim)

    @classmethod
    def tiny(cls, state_dim: int | None = 8, rope_slots: str = "sequence", **overrides) -> "ZImageBackbone":
        """A randomly initialised tiny Z-Image (see :data:`TINY_ZIMAGE_CONFIG`)."""
        return cls(ZImageTransformer2DModel(**{**TINY_ZIMAGE_CONFIG, **overrides}), state_dim=state_dim,
                   rope_slots=rope_slots)

    def set_rope_slots(self, rope_slots: str) -> "ZImageBackbone":
        """Choose the position layout: :data:`ZIMAGE_ROPE_SLOTS` (``"table_end"``: the authors')."""
        if rope_slots not in ZIMAGE_ROPE_SLOTS:
            raise ValueError(f"ZImageBackbone: rope_slots must be one of {ZIMAGE_ROPE_SLOTS}, got {rope_slots!r}.")
        self.rope_slots = rope_slots
        return self

    def install_recording_processors(self) -> None:
        """Recording processors on the main layers, stock ones on the refiners.

        ``ZImageTransformer2DModel`` (diffusers 0.43) does not mix in
        ``AttentionMixin``, so it has no ``set_attn_processor``; we call
        ``Attention.set_processor`` on every attention module, which is what
        ``set_attn_processor`` does for the models that have it.
        """
        for name, module in attention_modules(self.transformer).items():
            # names look like "layers.3.attention" / "noise_refiner.0.attention"
            group, index = name.split(".")[:2]
            if group == "layers":
                module.set_processor(RecordingZImageAttnProcessor(int(index), self._slot))
            elif group in ("noise_refiner", "context_refiner", "siglip_refiner"):
                # the same computation as the stock processor; a slot that is never filled records
                # nothing, and the fp32-softmax precision mode reaches the refiners too
                module.set_processor(RecordingZImageAttnProcessor(-1, RecorderSlot()))
            else:
                raise RuntimeError(f"unexpected attention module {name!r} in ZImageTransformer2DModel")

    def save_pretrained(self, path: str | os.PathLike, **kwargs) -> None:
        """Save the (pruned) transformer in diffusers format (the state projection lives in the policy checkpoint)."""
        self.transformer.save_pretrained(path, **kwargs)

    # -- ids / rope -----------------------------------------------------------------
    def image_slot(self, text_length: int) -> int:
        """Sequence-axis index of the current image: after the 32-padded caption, as the stock model places it
        (``"table_end"``: after the raw caption, ``raw_cap_len + 1`` as the authors)."""
        return text_length + 1 if self.rope_slots == "table_end" else _ceil(text_length) + 1

    @staticmethod
    def text_ids(length: int, device=None) -> torch.Tensor:
        """Caption ids ``(1 + j, 0, 0)`` (stock: a ``(length, 1, 1)`` grid starting at ``(1, 0, 0)``)."""
        ids = torch.zeros(length, 3, dtype=torch.long, device=device)
        ids[:, 0] = torch.arange(1, length + 1, device=device)
        return ids

    @staticmethod
    def image_ids(height: int, width: int, t: int, device=None) -> torch.Tensor:
        """Ids ``(t, h, w)`` of a ``height x width`` token grid (row-major, as the stock patchify)."""
        h, w = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
        ids = torch.empty(height * width, 3, dtype=torch.long, device=device)
        ids[:, 0] = t
        ids[:, 1] = h.flatten()
        ids[:, 2] = w.flatten()
        return ids

    def action_position_ids(self, chunk: int, offset: int, device=None) -> torch.Tensor:
        # sequence axis after the image slot T (T + 1 is the target stream's), like a caption
        # segment that follows an image in Z-Image's multi-image layout
        if self.rope_slots == "table_end":  # the authors: the last chunk + 1 slots of the table, the very last unused
            start = int(self.transformer.config.axes_lens[0]) - chunk - 1
        else:
            start = self.image_slot(offset) + 2
        ids = torch.zeros(chunk, 3, dtype=torch.long, device=device)
        ids[:, 0] = torch.arange(start, start + chunk, device=device)
        self._check_ids(ids)
        return ids

    def _check_ids(self, ids: torch.Tensor) -> None:
        lens = list(self.transformer.config.axes_lens)
        if ids.ndim != 2 or ids.shape[-1] != len(lens):
            raise ValueError(f"ZImageBackbone: position ids must be [N, {len(lens)}], got {tuple(ids.shape)}.")
        if not value_checks_enabled():  # a device sync; _check_extent bounds the same from python ints
            return
        if ids.numel() and (bool((ids < 0).any()) or any(int(ids[:, a].max()) >= lens[a] for a in range(len(lens)))):
            top = [int(ids[:, a].max()) for a in range(len(lens))] if ids.numel() else []
            raise ValueError(
                f"ZImageBackbone: position ids (max per axis {top}) exceed the RoPE table axes_lens={lens}; "
                "use shorter text/action chunks or smaller latents."
            )

    def _check_extent(self, max_t: int, height: int, width: int) -> None:
        # the same bound as _check_ids, from python ints (no device sync inside a pass)
        lens = list(self.transformer.config.axes_lens)
        if max_t >= lens[0] or height > lens[1] or width > lens[2]:
            raise ValueError(
                f"ZImageBackbone: position ids (sequence {max_t}, grid {height}x{width} tokens) exceed the RoPE "
                f"table axes_lens={lens}; use shorter text or smaller latents."
            )

    def _freqs(self, ids: torch.Tensor) -> torch.Tensor:
        return self.transformer.rope_embedder(ids)  # complex [N, head_dim / 2]

    def rope(self, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Z-Image's RoPE as real ``(cos, sin)`` ``[N, head_dim]``.

        Z-Image rotates consecutive channel pairs by complex multiplication;
        repeating each angle twice gives the same rotation through diffusers'
        ``apply_rotary_emb(..., use_real_unbind_dim=-1)``, which the action expert uses.
        """
        self._check_ids(position_ids)
        freqs = self._freqs(position_ids)
        return freqs.real.repeat_interleave(2, dim=-1), freqs.imag.repeat_interleave(2, dim=-1)

    # -- layout ---------------------------------------------------------------------
    @staticmethod
    def patchify(latent: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W]`` -> ``[B, (H/2)(W/2), 4C]`` in the stock ``_patchify_image`` order."""
        b, c, h, w = latent.shape
        x = latent.view(b, c, h // _PATCH, _PATCH, w // _PATCH, _PATCH)
        return x.permute(0, 2, 4, 3, 5, 1).reshape(b, (h // _PATCH) * (w // _PATCH), _PATCH * _PATCH * c)

    @staticmethod
    def unpatchify(tokens: torch.Tensor, channels: int, height: int, width: int) -> torch.Tensor:
        """Inverse of :meth:`patchify` (the stock ``unpatchify`` for one frame)."""
        b = tokens.shape[0]
        x = tokens.view(b, height // _PATCH, width // _PATCH, _PATCH, _PATCH, channels)
        return x.permute(0, 5, 1, 3, 2, 4).reshape(b, channels, height, width)

    # -- forward ---------------------------------------------------------------------
    def _layer(self, layer, *args):
        tr = self.transformer
        if torch.is_grad_enabled() and tr.gradient_checkpointing:
            return tr._gradient_checkpointing_func(layer, *args)
        return layer(*args)

    def _embed_image(self, latent, t_ids_slot, adaln, dtype):
        tr = self.transformer
        _, _, h, w = latent.shape
        x = tr.all_x_embedder[_EMBED_KEY](self.patchify(latent.to(dtype)))
        freqs = self._freqs(self.image_ids(h // _PATCH, w // _PATCH, t_ids_slot, device=latent.device))
        freqs = freqs[None].expand(x.shape[0], -1, -1)
        for layer in tr.noise_refiner:  # image-only refinement, timestep-modulated
            x = self._layer(layer, x, None, freqs, adaln)
        return x, freqs

    def _run(self, latent, text, text_mask, sigma, target, recorder: KVRecorder, compute_velocity: bool):
        tr = self.transformer
        b, c, h, w = latent.shape
        if c != self.latent_channels:
            raise ValueError(f"ZImageBackbone: latent has {c} channels, the model expects {self.latent_channels}.")
        if h % _PATCH or w % _PATCH:
            raise ValueError(f"ZImageBackbone: latent height and width must be even (patch size 2), got {h}x{w}.")
        dtype = tr.all_x_embedder[_EMBED_KEY].weight.dtype
        device = latent.device
        n_txt = text.shape[1]
        n_img = (h // _PATCH) * (w // _PATCH)
        slot = self.image_slot(n_txt)
        self._check_extent(slot + (target is not None), h // _PATCH, w // _PATCH)

        # Z-Image's time runs the other way: t = 1 - sigma (ZImagePipeline: t = (1000 - timestep) / 1000)
        t = 1.0 - sigma.float()
        adaln = tr.t_embedder(t * tr.t_scale).to(dtype)
        if target is None:
            x, x_freqs = self._embed_image(latent, slot, adaln, dtype)
            streams, freqs = [x], [x_freqs]
        else:
            # the clean conditioning stream is modulated as clean (t = 1), the noisy target at
            # t = 1 - sigma: Z-Image's own per-token convention for clean/noisy images (omni mode)
            clean = tr.t_embedder(torch.ones_like(t) * tr.t_scale).to(dtype)
            x, x_freqs = self._embed_image(latent, slot, clean, dtype)
            y, y_freqs = self._embed_image(target, slot + 1, adaln, dtype)
            streams, freqs = [x, y], [x_freqs, y_freqs]

        cap = tr.cap_embedder(text.to(dtype))
        cap_freqs = self._freqs(self.text_ids(n_txt, device=device))[None].expand(b, -1, -1)
        # text-only refinement; padded text keys are masked, except in the authors' layout (their refiner
        # runs on the whole padded caption)
        refiner_mask = None if self.rope_slots == "table_end" else text_mask
        for layer in tr.context_refiner:
            cap = self._layer(layer, cap, refiner_mask, cap_freqs)

        hidden = torch.cat([cap, *streams], dim=1)
        freqs_all = torch.cat([cap_freqs, *freqs], dim=1)
        seq = hidden.shape[1]
        ctx_len = n_txt + n_img
        key_ok = torch.cat([text_mask, torch.ones(b, seq - n_txt, dtype=torch.bool, device=device)], dim=1)
        if target is None:
            mask = key_ok  # [B, S]: the processor broadcasts it over queries and heads
            extra = (adaln, None, None, None)
        else:
            # text and current image must not see the target stream (a future/past
            # frame at train time, absent at inference)
            is_ctx = torch.arange(seq, device=device) < ctx_len
            allowed = is_ctx[None, :] | ~is_ctx[:, None]  # [S_q, S_k]
            mask = (allowed[None] & key_ok[:, None, :])[:, None]  # [B, 1, S, S]
            noisy = torch.ones(b, seq, dtype=torch.long, device=device)
            noisy[:, n_txt:ctx_len] = 0  # the current image takes the clean modulation
            extra = (None, noisy, adaln, clean)

        self._slot.recorder = recorder
        try:
            for layer in tr.layers:
                hidden = self._layer(layer, hidden, mask, freqs_all, *extra)
        finally:
            self._slot.recorder = None

        velocity = None
        if compute_velocity:
            stream = hidden[:, n_txt:ctx_len] if target is None else hidden[:, ctx_len:]
            out = tr.all_final_layer[_EMBED_KEY](stream, c=adaln)
            # the model predicts latent - noise; NowWAM's velocity is noise - latent
            velocity = -self.unpatchify(out, c, h, w)
        return velocity, key_ok[:, :ctx_len], n_txt
