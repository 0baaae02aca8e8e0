"""Text side of the observation encoders: a frozen Qwen3 turns instructions into tokens.

Both backbones read Qwen3 hidden states of the prompt

    "A video recorded from a robot's point of view executing the following instruction: {task}"

right-padded to a fixed context (128 tokens in NowWAM):

* FLUX.2 klein: layers ``(9, 18, 27)`` concatenated on the feature axis
  (``3 * 2560 = 7680`` features for klein-4B), as ``Flux2KleinPipeline._get_qwen3_prompt_embeds``.
* Z-Image: the second-to-last hidden state ``(-2,)`` (2560 features).

Instructions repeat across a dataset (a LIBERO suite has a few dozen), so
:class:`Qwen3TextEncoder` keeps an in-memory cache keyed by instruction string.
"""
from __future__ import annotations

import os
import re
from typing import Any, Iterable, Mapping, Sequence

import torch
import transformers
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from transformers import AutoTokenizer, PreTrainedTokenizerFast, Qwen3Config, Qwen3ForCausalLM, Qwen3Model

from nowwam.keys import INSTRUCTION_KEY, TEXT_EMBEDS_KEY, TEXT_MASK_KEY

__all__ = [
    "dtype_load_kwarg",
    "DEFAULT_PROMPT_TEMPLATE",
    "FLUX2_HIDDEN_LAYERS",
    "ZIMAGE_HIDDEN_LAYERS",
    "Qwen3TextEncoder",
    "TextEncoderModule",
    "build_tiny_tokenizer",
]

#: NowWAM's prompt; ``{task}`` is replaced by the instruction.
DEFAULT_PROMPT_TEMPLATE = "A video recorded from a robot's point of view executing the following instruction: {task}"
#: Hidden states read by FLUX.2 klein (indices into ``output.hidden_states``, 0 = embeddings).
FLUX2_HIDDEN_LAYERS: tuple[int, ...] = (9, 18, 27)
#: Hidden state read by Z-Image (second to last).
ZIMAGE_HIDDEN_LAYERS: tuple[int, ...] = (-2,)

_PAD, _UNK, _IM_START, _IM_END = "<pad>", "<unk>", "<|im_start|>", "<|im_end|>"
# A Qwen-shaped chat template, so that ``use_chat_template=True`` is testable offline.
_TINY_CHAT_TEMPLATE = (
    "{% for m in messages %}" + _IM_START + "{{ m['role'] }}\n{{ m['content'] }}" + _IM_END + "\n{% endfor %}"
    "{% if add_generation_prompt %}" + _IM_START + "assistant\n{% endif %}"
)
# Extra words of the tiny tokenizer beyond every LIBERO / LIBERO-Plus instruction word
# (``_tiny_vocab.LIBERO_WORDS``): the prompt template and the chat-template roles.
_TINY_CORPUS = (
    DEFAULT_PROMPT_TEMPLATE.format(task=""),
    "system user assistant",
)


def build_tiny_tokenizer(corpus: Iterable[str] = _TINY_CORPUS) -> PreTrainedTokenizerFast:
    """A real (word-level) fast tokenizer built locally: no download.

    Its vocabulary is every word of every LIBERO and LIBERO-Plus instruction
    (case kept; regenerate with ``python -m nowwam.pocket.vocab``) plus the words
    of ``corpus``, so distinct LIBERO instructions never encode identically.
    It has a ``<pad>`` (id 0) and ``<unk>`` token, Qwen's ``<|im_start|>`` /
    ``<|im_end|>`` special tokens and a Qwen-shaped chat template. Other words
    map to ``<unk>``, so any sentence still gives one token per word.
    ``name_or_path`` names the vocabulary by its hash, so caches keyed on the
    tokenizer change when the vocabulary does.

    Examples:
        >>> tok = build_tiny_tokenizer()
        >>> tok("put the ketchup in the basket")["input_ids"] == tok("put the butter in the basket")["input_ids"]
        False
        >>> tok.pad_token_id, tok.unk_token_id in tok("pick up the ketchup")["input_ids"]
        (0, False)
    """
    import hashlib

    from tokenizers import Tokenizer, models, pre_tokenizers

    from nowwam.modules.encoders._tiny_vocab import LIBERO_WORDS

    split = pre_tokenizers.Whitespace()
    words = set(LIBERO_WORDS) | {w for text in corpus for w, _ in split.pre_tokenize_str(text)}
    specials = [_PAD, _UNK, _IM_START, _IM_END]
    vocab = {w: i for i, w in enumerate(specials + sorted(words - set(specials)))}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token=_UNK))
    tok.pre_tokenizer = split
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=_PAD,
        unk_token=_UNK,
        additional_special_tokens=[_IM_START, _IM_END],
        padding_side="right",
    )
    fast.chat_template = _TINY_CHAT_TEMPLATE
    digest = hashlib.sha256("\n".join(vocab).encode()).hexdigest()[:12]
    fast.name_or_path = f"nowwam-tiny-wordlevel-{digest}"
    return fast


def dtype_load_kwarg(dtype: torch.dtype, version: str | None = None) -> dict[str, torch.dtype]:
    """The ``from_pretrained`` keyword that sets the weight dtype in this transformers version.

    transformers renamed ``torch_dtype`` to ``dtype`` in 4.56; both load in
    fp32 only when told (5.x otherwise keeps the checkpoint's dtype), so the
    dtype is always passed.

    Examples:
        >>> dtype_load_kwarg(torch.float32, "4.46.0"), dtype_load_kwarg(torch.float32, "5.1.0")
        ({'torch_dtype': torch.float32}, {'dtype': torch.float32})
    """
    major, minor = (int(part) for part in re.findall(r"\d+", transformers.__version__ if version is None else version)[:2])
    return {("dtype" if (major, minor) >= (4, 56) else "torch_dtype"): dtype}


def _subfolder_kw(subfolder: str | None) -> dict[str, str]:
    return {"subfolder": subfolder} if subfolder else {}


def _check_local(path: str, subfolder: str | None, what: str) -> None:
    """Clear error for a missing *local* folder (hub ids are left to transformers)."""
    looks_local = os.path.isabs(path) or path.startswith((".", "~")) or os.path.exists(path)
    if not looks_local:
        return
    target = os.path.join(os.path.expanduser(path), subfolder) if subfolder else os.path.expanduser(path)
    if not os.path.isdir(target):
        raise FileNotFoundError(f"No {what} folder at {target!r} (path={path!r}, subfolder={subfolder!r}).")


class Qwen3TextEncoder(nn.Module):
    """Frozen Qwen3 prompt encoder: instructions -> padded hidden-state tokens + mask.

    Each instruction is put into ``prompt_template`` (and, with
    ``use_chat_template=True``, into the tokenizer's chat template as a user
    turn, as the FLUX.2 klein pipeline does), tokenised right-padded and
    truncated to ``max_length``, and run through the model once. The hidden
    states listed in ``hidden_layers`` (indices into ``output.hidden_states``,
    0 being the embeddings) are concatenated along the feature axis. Padded
    positions are zero in the embeddings and False in the mask.

    Results are cached per instruction string, so a repeated instruction does
    not run the model again; the cache assumes frozen weights (call
    :meth:`clear_cache` after changing them). Encoding always runs under
    ``torch.no_grad()``.

    Args:
        model: a ``Qwen3Model``, or a ``Qwen3ForCausalLM`` whose base model is
            used (the LM head is never needed).
        tokenizer: a tokenizer with a pad token.
        max_length: context length ``L``. Defaults to 128.
        hidden_layers: hidden states to concatenate. Defaults to
            :data:`FLUX2_HIDDEN_LAYERS`; :data:`ZIMAGE_HIDDEN_LAYERS` for Z-Image.
        prompt_template: a format string with a ``{task}`` field.
        use_chat_template: wrap the prompt with ``tokenizer.apply_chat_template``.
        chat_template_kwargs: extra arguments of ``apply_chat_template``.
            Defaults to ``{"enable_thinking": False}`` (FLUX.2 klein; Z-Image uses True).
        cache: keep the per-instruction cache. Defaults to True.

    Examples:
        >>> enc = Qwen3TextEncoder.tiny(max_length=16)
        >>> embeds, mask = enc.encode(["pick up the bowl", "open the drawer"])
        >>> embeds.shape, mask.shape, enc.embed_dim
        (torch.Size([2, 16, 96]), torch.Size([2, 16]), 96)
        >>> bool((embeds[~mask] == 0).all())
        True
    """

    def __init__(
        self,
        model: Qwen3Model | Qwen3ForCausalLM,
        tokenizer: Any,
        *,
        max_length: int = 128,
        hidden_layers: Sequence[int] = FLUX2_HIDDEN_LAYERS,
        prompt_template: str = DEFAULT_PROMPT_TEMPLATE,
        use_chat_template: bool = False,
        chat_template_kwargs: Mapping[str, Any] | None = None,
        cache: bool = True,
    ) -> None:
        super().__init__()
        if isinstance(model, Qwen3ForCausalLM):
            model = model.model
        if not isinstance(model, Qwen3Model):
            raise TypeError(f"Qwen3TextEncoder: expected a Qwen3Model or Qwen3ForCausalLM, got {type(model).__name__}.")
        if not callable(tokenizer):
            raise TypeError(f"Qwen3TextEncoder: tokenizer must be callable, got {type(tokenizer).__name__}.")
        if getattr(tokenizer, "pad_token_id", None) is None:
            raise ValueError("Qwen3TextEncoder: the tokenizer has no pad token; set tokenizer.pad_token first.")
        if not isinstance(max_length, int) or max_length < 1:
            raise ValueError(f"Qwen3TextEncoder: max_length must be a positive int, got {max_length!r}.")
        n_states = model.config.num_hidden_layers + 1  # embeddings + one per layer
        layers = tuple(hidden_layers)
        if not layers or not all(isinstance(k, int) and -n_states <= k < n_states for k in layers):
            raise ValueError(
                f"Qwen3TextEncoder: hidden_layers must be a non-empty sequence of ints in "
                f"[{-n_states}, {n_states - 1}] for a {n_states - 1}-layer model, got {hidden_layers!r}."
            )
        if "{task}" not in prompt_template:
            raise ValueError(f"Qwen3TextEncoder: prompt_template must contain '{{task}}', got {prompt_template!r}.")
        if use_chat_template and not getattr(tokenizer, "chat_template", None):
            raise ValueError("Qwen3TextEncoder: use_chat_template=True but the tokenizer has no chat_template.")
        self.model = model
        self.tokenizer = tokenizer
        self.max_length = max_length
        self.hidden_layers = layers
        self.prompt_template = prompt_template
        self.use_chat_template = use_chat_template
        self.chat_template_kwargs = dict({"enable_thinking": False} if chat_template_kwargs is None else chat_template_kwargs)
        self.use_cache = cache
        # instruction -> embeddings of its valid tokens only [n, D]; padding is rebuilt on read.
        self._cache: dict[str, Tensor] = {}

    # -- pickling -----------------------------------------------------------
    # A policy sent to a spawned worker (MultiSyncCollector, a `spawn` pool) is pickled. transformers
    # installs its hidden-state capturing hooks as local closures on the first forward, which pickle
    # cannot serialise; so the language model travels as (class, config, weights) and is rebuilt on
    # arrival, hooks re-installed lazily by transformers as on any fresh model.
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        modules = dict(state["_modules"])
        model = modules.pop("model")
        state["_modules"] = modules
        state["_language_model"] = (type(model), model.config, model.state_dict(), model.dtype, model.training)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        cls, config, weights, dtype, training = state.pop("_language_model")
        self.__dict__.update(state)
        model = cls(config).to(dtype)
        # assign: the tensors arrive as pickled (a collector may ship them on the meta device and
        # send the weights afterwards); copying would fail on meta and double the memory otherwise.
        model.load_state_dict(weights, assign=True)
        model.train(training)
        self._modules["model"] = model

    # -- shape contract -----------------------------------------------------
    @property
    def hidden_size(self) -> int:
        return int(self.model.config.hidden_size)

    @property
    def embed_dim(self) -> int:
        """Feature size ``D`` of the output: ``len(hidden_layers) * hidden_size``."""
        return len(self.hidden_layers) * self.hidden_size

    @property
    def device(self) -> torch.device:
        return self.model.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.dtype

    # -- prompts ------------------------------------------------------------
    def format_prompt(self, instruction: str) -> str:
        """The exact text given to the tokenizer for ``instruction``."""
        text = self.prompt_template.format(task=instruction)
        if self.use_chat_template:
            text = self.tokenizer.apply_chat_template(
                [{"role": "user", "content": text}],
                tokenize=False,
                add_generation_prompt=True,
                **self.chat_template_kwargs,
            )
        return text

    @staticmethod
    def _check_instructions(instructions: Sequence[str]) -> list[str]:
        if isinstance(instructions, str) or not isinstance(instructions, Sequence):
            raise TypeError(
                f"Qwen3TextEncoder: expected a list of instruction strings, got {type(instructions).__name__}."
            )
        if len(instructions) == 0:
            raise ValueError("Qwen3TextEncoder: got an empty instruction list.")
        for i, s in enumerate(instructions):
            if not isinstance(s, str):
                raise TypeError(f"Qwen3TextEncoder: instruction {i} is a {type(s).__name__}, expected str: {s!r}.")
        return list(instructions)

    # -- model ----------------------------------------------------------------
    @torch.no_grad()
    def _run(self, instructions: list[str]) -> tuple[Tensor, Tensor]:
        """Run the model on ``instructions`` (no cache): ``(embeds [N, L, D], mask [N, L])``."""
        inputs = self.tokenizer(
            [self.format_prompt(s) for s in instructions],
            padding="max_length",
            truncation=True,
            max_length=self.max_length,
            padding_side="right",
            return_tensors="pt",
        )
        mask = inputs["attention_mask"].to(self.device).bool()
        empty = (~mask.any(-1)).nonzero().flatten().tolist()
        if empty:
            raise ValueError(
                f"Qwen3TextEncoder: instruction(s) {[instructions[i] for i in empty]!r} produce no token; "
                "a fully padded prompt would leave nothing to attend to."
            )
        out = self.model(
            input_ids=inputs["input_ids"].to(self.device),
            attention_mask=mask.long(),
            output_hidden_states=True,
            use_cache=False,
        )
        # Same layout as the FLUX.2 pipeline's stack/permute/reshape: layer-major features.
        embeds = torch.cat([out.hidden_states[k] for k in self.hidden_layers], dim=-1)
        # Causal attention + right padding: real tokens never see the pads, whose outputs we zero.
        return embeds * mask.unsqueeze(-1).to(embeds.dtype), mask

    def _padded(self, valid: Tensor) -> tuple[Tensor, Tensor]:
        n = valid.shape[0]
        embeds = valid.new_zeros(self.max_length, valid.shape[-1])
        embeds[:n] = valid
        mask = torch.zeros(self.max_length, dtype=torch.bool, device=valid.device)
        mask[:n] = True
        return embeds, mask

    def encode(self, instructions: Sequence[str]) -> tuple[Tensor, Tensor]:
        """Encode a batch of instructions.

        Args:
            instructions: non-empty list of strings (repeats are fine).

        Returns:
            ``(embeds, mask)``: float ``[B, L, D]`` with zeros at padded
            positions, bool ``[B, L]`` with True on real tokens.

        Raises:
            TypeError: not a list, or a non-string element.
            ValueError: an empty list, or a prompt with no token.
        """
        instructions = self._check_instructions(instructions)
        unique = list(dict.fromkeys(instructions))
        if not self.use_cache:
            embeds, mask = self._run(unique)
            row = {s: i for i, s in enumerate(unique)}
            idx = torch.tensor([row[s] for s in instructions], device=embeds.device)
            return embeds[idx], mask[idx]
        missing = [s for s in unique if s not in self._cache]
        if missing:
            embeds, mask = self._run(missing)
            for s, e, m in zip(missing, embeds, mask):
                self._cache[s] = e[: int(m.sum())].clone()
        pairs = [self._padded(self._cache[s].to(self.device)) for s in instructions]
        return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])

    def forward(self, instructions: Sequence[str]) -> tuple[Tensor, Tensor]:
        return self.encode(instructions)

    def precompute(self, instructions: Iterable[str], batch_size: int = 32) -> dict[str, tuple[Tensor, Tensor]]:
        """Encode every distinct instruction once, ``batch_size`` at a time.

        Fills the cache (when enabled) and returns ``{instruction: (embeds [L, D], mask [L])}``.

        Examples:
            >>> enc = Qwen3TextEncoder.tiny(max_length=8)
            >>> table = enc.precompute(["open the drawer", "open the drawer", "turn on the stove"])
            >>> sorted(table), table["open the drawer"][0].shape
            (['open the drawer', 'turn on the stove'], torch.Size([8, 96]))
        """
        if batch_size < 1:
            raise ValueError(f"Qwen3TextEncoder.precompute: batch_size must be >= 1, got {batch_size}.")
        unique = list(dict.fromkeys(self._check_instructions(list(instructions))))
        table: dict[str, tuple[Tensor, Tensor]] = {}
        for start in range(0, len(unique), batch_size):
            chunk = unique[start : start + batch_size]
            embeds, mask = self.encode(chunk)
            table.update((s, (e, m)) for s, e, m in zip(chunk, embeds, mask))
        return table

    def clear_cache(self) -> None:
        """Forget every cached instruction."""
        self._cache.clear()

    @property
    def cached_instructions(self) -> list[str]:
        return list(self._cache)

    # -- construction ---------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls,
        path_or_id: str | os.PathLike,
        subfolder_text_encoder: str | None = "text_encoder",
        subfolder_tokenizer: str | None = "tokenizer",
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        load_kwargs: Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> "Qwen3TextEncoder":
        """Load the Qwen3 text encoder and its tokenizer from a pipeline folder (or hub id).

        The base ``Qwen3Model`` is loaded, also from a ``Qwen3ForCausalLM``
        checkpoint (the LM head is dropped, it is never used).

        Args:
            path_or_id: local pipeline folder or hub id (network needed).
            subfolder_text_encoder: model folder inside it (``None``: the root).
            subfolder_tokenizer: tokenizer folder inside it (``None``: the root).
            dtype: weight dtype, fp32 by default (``torch.bfloat16``: the
                authors'); always passed to transformers, whose own default
                differs between versions (4.x: fp32, 5.x: the checkpoint's).
            device: where to put the model.
            load_kwargs: extra ``from_pretrained`` arguments for both loads
                (``revision``, ``local_files_only``, ...).
            **kwargs: constructor arguments (``max_length``, ``hidden_layers``, ...).

        Raises:
            FileNotFoundError: a local path lacking one of the folders.
        """
        path = os.fspath(path_or_id)
        _check_local(path, subfolder_text_encoder, "text encoder")
        _check_local(path, subfolder_tokenizer, "tokenizer")
        load = dict(load_kwargs or {})
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"Qwen3TextEncoder.from_pretrained: dtype must be a floating torch.dtype, got {dtype!r}.")
        model_kw = dict(load, **dtype_load_kwarg(dtype))
        model = Qwen3Model.from_pretrained(path, **_subfolder_kw(subfolder_text_encoder), **model_kw)
        tokenizer = AutoTokenizer.from_pretrained(path, **_subfolder_kw(subfolder_tokenizer), **load)
        if device is not None:
            model = model.to(device)
        return cls(model.eval(), tokenizer, **kwargs)

    def save_pretrained(
        self,
        directory: str | os.PathLike,
        subfolder_text_encoder: str | None = "text_encoder",
        subfolder_tokenizer: str | None = "tokenizer",
    ) -> None:
        """Write model and tokenizer where :meth:`from_pretrained` finds them."""
        root = os.fspath(directory)
        self.model.save_pretrained(os.path.join(root, subfolder_text_encoder or ""))
        self.tokenizer.save_pretrained(os.path.join(root, subfolder_tokenizer or ""))

    @classmethod
    def tiny(
        cls,
        *,
        hidden_size: int = 32,
        num_layers: int = 3,
        num_heads: int = 2,
        head_dim: int = 16,
        hidden_layers: Sequence[int] = (1, 2, 3),
        seed: int = 0,
        tokenizer: Any = None,
        **kwargs: Any,
    ) -> "Qwen3TextEncoder":
        """A random tiny ``Qwen3Model`` and a locally built tokenizer, for tests.

        Args:
            hidden_size, num_layers, num_heads, head_dim: model size.
            hidden_layers: hidden states to read. Defaults to ``(1, 2, 3)``
                (three of them, like FLUX.2's ``(9, 18, 27)``).
            seed: seed of the random weights (the global RNG is left untouched).
            tokenizer: defaults to :func:`build_tiny_tokenizer`.
            **kwargs: other constructor arguments.
        """
        tokenizer = build_tiny_tokenizer() if tokenizer is None else tokenizer
        config = Qwen3Config(
            vocab_size=len(tokenizer),
            hidden_size=hidden_size,
            intermediate_size=2 * hidden_size,
            num_hidden_layers=num_layers,
            num_attention_heads=num_heads,
            num_key_value_heads=max(1, num_heads // 2),
            head_dim=head_dim,
            max_position_embeddings=max(512, kwargs.get("max_length", 128)),
            tie_word_embeddings=True,  # as Qwen3-4B
            pad_token_id=tokenizer.pad_token_id,
        )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = Qwen3Model(config)
        return cls(model.eval(), tokenizer, hidden_layers=hidden_layers, **kwargs)

    def extra_repr(self) -> str:
        return (
            f"max_length={self.max_length}, hidden_layers={self.hidden_layers}, embed_dim={self.embed_dim}, "
            f"use_chat_template={self.use_chat_template}, cached={len(self._cache)}"
        )


# -- TensorDict module ----------------------------------------------------------
def _flatten_strings(value: Any, key: NestedKey, numel: int) -> list[str]:
    if isinstance(value, NonTensorStack):
        value = value.tolist()
    elif isinstance(value, NonTensorData):
        value = value.data
    if isinstance(value, str):
        return [value] * numel  # one instruction shared by the whole batch
    flat: list[Any] = []

    def walk(v: Any) -> None:
        if isinstance(v, (list, tuple)):
            for item in v:
                walk(item)
        else:
            flat.append(v)

    walk(value)
    if len(flat) != numel:
        raise ValueError(f"TextEncoderModule: {key!r} holds {len(flat)} instruction(s) for a batch of {numel}.")
    return flat


class TextEncoderModule(TensorDictModuleBase):
    """Read the instruction strings of a tensordict and write text tokens and mask.

    The instruction entry may be a ``NonTensorStack`` of strings (one per batch
    element, any batch rank), a ``NonTensorData`` string shared by the batch, or
    a (nested) list. Outputs are ``[*B, L, D]`` and ``[*B, L]``.

    Args:
        encoder: a :class:`Qwen3TextEncoder`.
        in_key: instruction key. Defaults to :data:`~nowwam.keys.INSTRUCTION_KEY`.
        embeds_key: defaults to :data:`~nowwam.keys.TEXT_EMBEDS_KEY`.
        mask_key: defaults to :data:`~nowwam.keys.TEXT_MASK_KEY`.

    Examples:
        >>> from tensordict import TensorDict, NonTensorStack
        >>> from nowwam.keys import INSTRUCTION_KEY, TEXT_EMBEDS_KEY, TEXT_MASK_KEY
        >>> module = TextEncoderModule(Qwen3TextEncoder.tiny(max_length=16))
        >>> td = TensorDict({INSTRUCTION_KEY: NonTensorStack("open the drawer", "put the bowl")}, batch_size=[2])
        >>> td = module(td)
        >>> td[TEXT_EMBEDS_KEY].shape, td[TEXT_MASK_KEY].shape
        (torch.Size([2, 16, 96]), torch.Size([2, 16]))
    """

    def __init__(
        self,
        encoder: Qwen3TextEncoder,
        in_key: NestedKey = INSTRUCTION_KEY,
        embeds_key: NestedKey = TEXT_EMBEDS_KEY,
        mask_key: NestedKey = TEXT_MASK_KEY,
    ) -> None:
        super().__init__()
        if not callable(getattr(encoder, "encode", None)):
            raise TypeError(f"TextEncoderModule: encoder must have an encode() method, got {type(encoder).__name__}.")
        self.encoder = encoder
        self.in_keys = [in_key]
        self.out_keys = [embeds_key, mask_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"TextEncoderModule: missing instruction at key {key!r}; "
                f"available keys: {sorted(map(str, tensordict.keys(True, True)))}."
            )
        batch = tensordict.batch_size
        strings = _flatten_strings(value, key, batch.numel())
        embeds, mask = self.encoder.encode(strings)
        tensordict.set(self.out_keys[0], embeds.reshape(*batch, *embeds.shape[1:]))
        tensordict.set(self.out_keys[1], mask.reshape(*batch, mask.shape[-1]))
        return tensordict
