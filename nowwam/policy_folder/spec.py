"""How to rebuild a policy's frozen image and text encoders, and where their files are looked for.

A policy folder names each frozen part in one of three ways, never by a local
absolute path (which does not exist on the next machine):

* ``None``: the seeded tiny random encoder (tests, CPU tutorials);
* ``"."`` (or ``"./sub"``): files stored *in the policy folder* (pipeline
  layout: ``vae/``, ``text_encoder/``, ``tokenizer/``), resolved against that
  folder (symlinks that leave it are refused), never the working directory;
* a hub id (``"org/name"``) with an optional revision after ``@``
  (``"org/name@<commit>"``, the notation timm's ``hf-hub:`` names use), for a
  part that is unchanged from its hub release.

Examples:
    >>> resolve_part(None, "/policies/p", "vae") is None
    True
    >>> resolve_part("black-forest-labs/FLUX.2-klein-4B@0a1b2c", "/policies/p", "vae")
    ('black-forest-labs/FLUX.2-klein-4B', '0a1b2c')
    >>> resolve_part("/home/me/flux", "/policies/p", "vae")
    Traceback (most recent call last):
    ...
    ValueError: /policies/p/config.json: encoders.vae='/home/me/flux' is a local absolute path; a policy folder names a frozen part by a hub id or a path inside the folder ('.')
"""
from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from nowwam.hub_cache import resolve_link

__all__ = ["EncoderSpec", "ENCODER_DTYPES", "TINY_TEXT_OPTIONS", "TINY_TEXT_MAX_BYTES", "check_tiny_text",
           "tiny_text_size", "resolve_part", "is_hub_id", "split_revision"]

#: weight dtypes of the frozen encoders: fp32 (the default, and what every run stored before the
#: field existed) or bf16 (the authors': their VAE and Qwen run in bf16, ``nowwam/policy.py`` of
#: github.com/xmz111/NowWAM)
ENCODER_DTYPES = {"fp32": "float32", "bf16": "bfloat16"}
#: fields added after runs were stored: left out of :meth:`EncoderSpec.to_dict` at their default, so
#: a stored identity or policy document written before them compares equal to the same spec today
_LATER_FIELDS = {"dtype": "fp32"}

#: the options of the seeded tiny random text encoder (``Qwen3TextEncoder.tiny``) and their defaults there
TINY_TEXT_OPTIONS: dict[str, int] = {"hidden_size": 32, "num_layers": 3, "num_heads": 2, "head_dim": 16,
                                     "max_length": 128, "seed": 0}
#: largest tiny random text encoder a spec may ask for: its fp32 weights plus one prompt's activations.
#: Each option is bounded alone, but their product is what is allocated (hidden_size x num_layers ...);
#: the tiny encoders of tests and tutorials take well under a megabyte.
TINY_TEXT_MAX_BYTES = 1 << 30
#: an upper bound of the tiny tokenizer's vocabulary (about 1.1 k words), so no tokenizer is built to estimate
_TINY_VOCAB_BOUND = 4096

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]{0,95}(/[A-Za-z0-9][\w.-]{0,95})?(@[\w./-]{1,128})?$")
#: the folders a frozen part's files sit in (pipeline layout)
_SUBFOLDERS = {"vae": ("vae",), "text_encoder": ("text_encoder", "tokenizer")}


def is_hub_id(value: str) -> bool:
    """Whether ``value`` reads as a hub repository id (``name``, ``org/name``, ``org/name@rev``), not a path.

    Examples:
        >>> is_hub_id("org/model"), is_hub_id("org/model@v1"), is_hub_id("./vae"), is_hub_id("/abs"), is_hub_id("a/../b")
        (True, True, False, False, False)
    """
    return bool(_HUB_ID.match(value)) and ".." not in value


def split_revision(value: str) -> tuple[str, str | None]:
    """``"org/name@rev"`` -> ``("org/name", "rev")``; no ``@``: revision None (the hub's default branch).

    Examples:
        >>> split_revision("org/name@0a1b2c"), split_revision("org/name")
        (('org/name', '0a1b2c'), ('org/name', None))
    """
    repo, _, revision = value.partition("@")
    return repo, revision or None


def resolve_part(value: str | None, folder: str | os.PathLike | None, what: str) -> str | tuple[str, str | None] | None:
    """Where to load a frozen part from: a path inside ``folder``, ``(hub id, revision)``, or None (tiny).

    ``folder=None`` (a training run folder on the machine that trained it)
    takes ``value`` as given: a local path there, or a hub id. Inside a policy
    folder, every file of the part must resolve inside the folder (a planted
    symlink is refused by name).
    """
    if value is None or folder is None:
        return value
    where = f"{Path(folder) / 'config.json'}: encoders.{what}={value!r}"
    if not isinstance(value, str) or not value:
        raise ValueError(f"{where} must be a hub id, '.' or null")
    if value == "." or value.startswith("./"):
        root = resolve_link(Path(folder) / value, folder, f"encoders.{what}")
        for sub in _SUBFOLDERS.get(what, ()):
            for path in [root / sub, *(root / sub).rglob("*")] if (root / sub).exists() else []:
                resolve_link(path, folder, f"encoders.{what} file")
        return str(root)
    if os.path.isabs(value) or value.startswith("~"):
        raise ValueError(f"{where} is a local absolute path; a policy folder names a frozen part by a hub id or a "
                         "path inside the folder ('.')")
    if not is_hub_id(value):
        raise ValueError(f"{where} is neither a hub id ('org/name[@revision]') nor a path inside the folder ('./...')")
    return split_revision(value)


def tiny_text_size(tiny: Mapping[str, int]) -> tuple[int, int]:
    """``(parameters, bytes)`` the tiny random text encoder with options ``tiny`` allocates, from the values alone.

    The parameters are those of the ``Qwen3Model`` that ``Qwen3TextEncoder.tiny``
    builds (tied embeddings, ``intermediate_size = 2 * hidden_size``, half as
    many key/value heads); the bytes count them in fp32 plus the activations of
    one prompt padded to ``max_length`` (every layer's hidden states, which
    the encoder keeps, and one layer's attention weights).

    Examples:
        >>> tiny_text_size({"hidden_size": 16, "head_dim": 8})[0] < 100_000
        True
    """
    o = {**TINY_TEXT_OPTIONS, **tiny}
    h, n, heads, hd, length = o["hidden_size"], o["num_layers"], o["num_heads"], o["head_dim"], o["max_length"]
    kv = max(1, heads // 2)
    per_layer = 2 * h * heads * hd + 2 * h * kv * hd + 3 * h * (2 * h) + 2 * h + 2 * hd
    params = _TINY_VOCAB_BOUND * h + n * per_layer + h
    activations = (n + 1) * length * h + heads * length * length + 2 * length * h
    return params, 4 * (params + activations)


def check_tiny_text(tiny: Any, *, where: str = "encoders") -> None:
    """Refuse tiny text options that are unknown, not ints in 1..65536, or together too large to build.

    Checked before anything is allocated (a policy folder's ``config.json``
    is read through :meth:`EncoderSpec.from_dict`, which calls this), so a
    small config cannot ask for gigabytes.

    Raises:
        ValueError: naming the option(s) and, for a too large encoder, the estimate and the bound.

    Examples:
        >>> check_tiny_text({"hidden_size": 16, "head_dim": 8})
        >>> check_tiny_text({"hidden_size": 8192, "num_layers": 64})
        Traceback (most recent call last):
        ...
        ValueError: encoders.tiny_text: hidden_size=8192, num_layers=64 ask for a tiny text encoder of about 25.9 G parameters (103.7 GB), beyond the bound of 1.1 GB
    """
    if not isinstance(tiny, Mapping) or not all(
            isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 65536 for v in tiny.values()):
        raise ValueError(f"{where}.tiny_text must map options to ints in 1..65536, got {tiny!r}")
    unknown = sorted(set(tiny) - set(TINY_TEXT_OPTIONS))
    if unknown:
        raise ValueError(f"{where}.tiny_text: unknown option(s) {unknown}; known: {sorted(TINY_TEXT_OPTIONS)}")
    params, size = tiny_text_size(tiny)
    if size > TINY_TEXT_MAX_BYTES:
        fields = ", ".join(f"{k}={v}" for k, v in tiny.items() if k != "seed")
        raise ValueError(f"{where}.tiny_text: {fields} ask for a tiny text encoder of about {params / 1e9:.1f} G "
                         f"parameters ({size / 1e9:.1f} GB), beyond the bound of {TINY_TEXT_MAX_BYTES / 1e9:.1f} GB")


@dataclass
class EncoderSpec:
    """How to rebuild the image and text encoders a policy was trained with.

    ``vae`` / ``text_encoder`` are diffusers / transformers folders or hub ids
    (see :func:`resolve_part` for what a policy folder allows); None means the
    seeded tiny random encoder with ``tiny_text`` options.

    ``dtype`` is the frozen encoders' weight dtype (:data:`ENCODER_DTYPES`):
    ``"fp32"`` by default (CPU runs), ``"bf16"`` in the authors' presets.
    Store a spec with :meth:`to_dict` (a run's data identity, a policy
    document): a field added later is left out while at its default, so
    identities stored before it still compare equal.

    Examples:
        >>> spec = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8})
        >>> EncoderSpec.from_dict(spec.to_dict()) == spec, "dtype" in spec.to_dict()
        (True, False)
        >>> EncoderSpec(dtype="bf16").to_dict()["dtype"]
        'bf16'
    """

    backbone: str = "flux2"
    image_size: int = 224
    vae: str | None = None
    text_encoder: str | None = None
    text_hidden_layers: tuple[int, ...] = (9, 18, 27)
    tiny_text: dict[str, Any] = field(default_factory=dict)
    #: context length of a pretrained ``text_encoder`` (None: the encoder's default, 128)
    text_max_length: int | None = None
    use_chat_template: bool = False  #: Qwen chat template around the prompt (the authors': on)
    dtype: str = "fp32"  #: weight dtype of the VAE and the text encoder (ENCODER_DTYPES)

    def to_dict(self) -> dict[str, Any]:
        """The spec as stored: :func:`dataclasses.asdict` without the later fields left at their default."""
        out = dataclasses.asdict(self)
        for name, default in _LATER_FIELDS.items():
            if out[name] == default:
                del out[name]
        return out

    @property
    def torch_dtype(self) -> torch.dtype:
        """``dtype`` as a ``torch.dtype``."""
        return getattr(torch, ENCODER_DTYPES[self.dtype])

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str = "encoders") -> "EncoderSpec":
        """The spec a config stores, checked field by field (unknown fields and wrong types are named)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(names)}")
        out = dict(data)
        size = out.get("image_size", 224)
        if isinstance(size, bool) or not isinstance(size, int) or not 8 <= size <= 4096:
            raise ValueError(f"{where}.image_size must be an int in 8..4096, got {size!r}")
        layers = out.get("text_hidden_layers", (9, 18, 27))
        if not isinstance(layers, (list, tuple)) or not layers or not all(
                isinstance(i, int) and not isinstance(i, bool) and -1024 <= i <= 1024 for i in layers):
            raise ValueError(f"{where}.text_hidden_layers must be a non-empty list of layer indices, got {layers!r}")
        out["text_hidden_layers"] = tuple(layers)
        for name in ("backbone", "vae", "text_encoder"):
            if out.get(name) is not None and not isinstance(out[name], str):
                raise ValueError(f"{where}.{name} must be a string or null, got {out[name]!r}")
        check_tiny_text(out.get("tiny_text", {}), where=where)  # before anything is built: the product is bounded
        length = out.get("text_max_length")
        if length is not None and (isinstance(length, bool) or not isinstance(length, int) or not 0 < length <= 65536):
            raise ValueError(f"{where}.text_max_length must be an int in 1..65536 or null, got {length!r}")
        if not isinstance(out.get("use_chat_template", False), bool):
            raise ValueError(f"{where}.use_chat_template must be true or false, got {out['use_chat_template']!r}")
        if out.get("dtype", "fp32") not in ENCODER_DTYPES:
            raise ValueError(f"{where}.dtype must be one of {sorted(ENCODER_DTYPES)}, got {out['dtype']!r}")
        return cls(**out)

    def build(self, folder: str | os.PathLike | None = None):
        """The ``(image, text)`` encoders; paths are resolved against ``folder`` (see :func:`resolve_part`)."""
        from nowwam.modules.backbones import backbone_class
        from nowwam.modules.encoders import Qwen3TextEncoder

        family = backbone_class(self.backbone)  # an unknown family is refused by name, not given Z-Image's VAE
        image_cls = family.latent_encoder_class()
        vae, vae_rev = _source(resolve_part(self.vae, folder, "vae"))
        text_src, text_rev = _source(resolve_part(self.text_encoder, folder, "text_encoder"))
        # weights from safetensors only: a folder someone sent may not carry a pickled .bin
        if self.dtype not in ENCODER_DTYPES:
            raise ValueError(f"EncoderSpec.dtype must be one of {sorted(ENCODER_DTYPES)}, got {self.dtype!r}")
        dtype = self.torch_dtype
        image = (image_cls.from_pretrained(vae, use_safetensors=True, torch_dtype=dtype,
                                           **({"revision": vae_rev} if vae_rev else {}))
                 if vae else image_cls.tiny().to(dtype))
        layers = tuple(self.text_hidden_layers)
        # the chat template renders as the backbone's own pipeline: FLUX.2-klein's with enable_thinking=False,
        # diffusers' ZImagePipeline with enable_thinking=True (the authors' Z-Image code shows no other value)
        chat = {"use_chat_template": bool(self.use_chat_template),
                "chat_template_kwargs": {"enable_thinking": family.chat_template_thinking}}
        if text_src:
            length = {} if self.text_max_length is None else {"max_length": int(self.text_max_length)}
            load = {"revision": text_rev} if text_rev else {}
            text = Qwen3TextEncoder.from_pretrained(text_src, hidden_layers=layers, load_kwargs=load, dtype=dtype,
                                                    **length, **chat)
        else:
            check_tiny_text(self.tiny_text, where="EncoderSpec")  # a spec made in code, not read by from_dict
            text = Qwen3TextEncoder.tiny(hidden_layers=layers, **self.tiny_text, **chat).to(dtype)
        return image, text


def _source(part: str | tuple[str, str | None] | None) -> tuple[str | None, str | None]:
    if isinstance(part, tuple):
        return part
    if part is not None and is_hub_id(part) and "@" in part:  # a run folder's spec may name a revision too
        return split_revision(part)
    return part, None
