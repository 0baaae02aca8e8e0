"""Import a checkpoint released in the authors' format into a NowWAM policy folder.

The authors' evaluation code (github xmz111/NowWAM, ``nowwam/policy.py``;
written by ``training/export.py`` and ``training/robocasa.py``) fixes the
format of a released policy: a folder with

* ``model.pth`` -- a torch-saved plain dict ``{"mot": {...}, "proprio_encoder": {...}}``
  of tensors. ``mot`` is their mixture-of-transformers: ``mixtures.video.*``
  (the FLUX.2 reference transformer under ``transformer.``, its
  ``double_blocks`` / ``single_blocks`` also registered directly) and
  ``mixtures.action.*`` (their ``ActionDiTFlux2``); ``proprio_encoder`` is the
  state projection (``Linear(proprio_dim, 7680)``) into the text stream;
* ``dataset_stats.json`` -- LIBERO: ``{"state"|"action": {"default": {"global_min", "global_max"}}}``
  (min-max to ``[-1, 1]``, a dim of range ``< 1e-4`` kept as ``x - min``,
  state clamped to ``[-5, 5]``); RoboCasa: ``{"proprio"|"actions": {"mean", "std"}}``
  (z-score, the state on dims 0, 1, 2, 9, 10, 11 only, clipped to ``[-5, 5]``);
* ``config.json`` -- their evaluation config (``double_blocks``,
  ``single_blocks``, ``action_dim``, ``proprio_dim``, ``action_hidden_dim``,
  ``action_regression``, ``num_inference_steps``, ``sigma_shift``,
  ``action_horizon``, ``replan_steps``, ``qwen_hidden_layers``, ``qwen_thinking``, ...).

:func:`import_authors` maps the tensors onto :class:`~nowwam.modules.NowWAM`
(FLUX.2 reference names onto diffusers' ``Flux2Transformer2DModel``: fused
``qkv`` split into ``to_q/to_k/to_v``, the final and head adaLN from their
``(shift, scale)`` order to ours ``(scale, shift)``; the action expert onto
:class:`~nowwam.modules.action_expert_mirrored.MirroredActionExpert`, whose
head has a bias where theirs has none: it is set to zero), turns the
statistics into a :class:`~nowwam.data.BoundsNormalize` and writes a policy
folder that :meth:`NowWAMPolicy.from_pretrained` loads.

Nothing is unpickled: ``model.pth`` is read with ``torch.load(weights_only=True)``
(tensors and plain containers only), and anything but a dict of the two
groups of named tensors is refused, naming the file and the key.

Nothing is allocated from their sizes unchecked: the JSON files are read
only below :data:`AUTHORS_JSON_MAX_BYTES`, every size in ``config.json`` is
bounded (:data:`~nowwam.modules.model.MODEL_BOUNDS`, the error naming their
field), and the model is first built on the ``meta`` device and every
tensor of ``model.pth`` compared with it, so the real model is never larger
than the checkpoint it is filled from.

The folder is scored the authors' way by default: its encoders load in bf16
(their VAE and Qwen ran in bf16; ``encoder_dtype``) and the ``eval`` section
of its ``config.json`` (what ``python -m nowwam.eval --policy`` reads) holds
their evaluation, :data:`AUTHORS_EVAL`: the ``long`` protocol with the
stored-state rollout, ``bf16_fp32_residual`` precision and the LIBERO-Plus
instruction verbatim, with their ``replan_steps`` as the actions executed.

The encoders must be the ones the checkpoint was trained with: encoders
whose feature sizes do not fit its transformer are refused before anything
is written, and a folder with random (tiny) encoders says so in its card
and on the console. On the command line, ``--vae`` and a text encoder
(``--text-encoder`` or their config's ``text_encoder``) are required.
"""
from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from nowwam.data.normalize import NORMALIZER_RULES, BoundsNormalize
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
from nowwam.modules.model import MODEL_BOUNDS, NowWAM, check_model_sizes
from nowwam.policy_folder.folder import NowWAMPolicy
from nowwam.policy_folder.spec import ENCODER_DTYPES, EncoderSpec
from nowwam.safe_load import read_json_bounded

__all__ = ["import_authors", "read_authors_checkpoint", "authors_state_to_nowwam", "authors_normalizer",
           "authors_model_config", "random_encoders", "AUTHORS_EVAL", "AUTHORS_ENCODER_DTYPE", "AUTHORS_FILES",
           "AUTHORS_JSON_MAX_BYTES", "ROBOCASA_STATE_DIMS"]

logger = logging.getLogger(__name__)

#: the files of a released checkpoint folder
AUTHORS_FILES = ("model.pth", "dataset_stats.json", "config.json")
#: state dims their RoboCasa z-score touches (``training/robocasa_data.py``, ``STATE_INDICES``)
ROBOCASA_STATE_DIMS = (0, 1, 2, 9, 10, 11)
_GROUPS = {"mot", "proprio_encoder"}
#: how the authors scored their policies (their eval/libero.py and nowwam/policy.py): the ``eval`` section of an
#: imported folder's config.json, the values of the ``libero_authors`` preset (nowwam.training.config)
AUTHORS_EVAL = {"protocol": "long", "liberoplus_rollout": "stored_state", "precision": "bf16_fp32_residual",
                "liberoplus_task_string": "verbatim"}
#: their VAE and Qwen weights' dtype (``EncoderSpec.dtype``)
AUTHORS_ENCODER_DTYPE = "bf16"
#: largest ``config.json`` / ``dataset_stats.json`` read (theirs hold a few settings and per-dim vectors: kilobytes)
AUTHORS_JSON_MAX_BYTES = 16 << 20
#: their config's size fields -> ours (bounded by MODEL_BOUNDS before anything is built)
_SIZE_FIELDS = {"double_blocks": "keep_double", "single_blocks": "keep_single", "action_hidden_dim": "expert_width",
                "action_dim": "action_dim", "proprio_dim": "state_dim", "action_horizon": "chunk_size",
                "num_inference_steps": "flow_steps"}

Fn = Callable[[torch.Tensor], torch.Tensor]


def _same(t: torch.Tensor) -> torch.Tensor:
    return t


def _third(i: int) -> Fn:
    return lambda t: t.chunk(3, dim=0)[i]


def _swap_halves(t: torch.Tensor) -> torch.Tensor:
    shift, scale = t.chunk(2, dim=0)  # theirs: (shift, scale); ours: (scale, shift)
    return torch.cat([scale, shift])


def _video_map(n_double: int, n_single: int) -> dict[str, tuple[str, Fn]]:
    """Our ``backbone.transformer.*`` name -> (their ``mixtures.video.transformer.*`` name, transform)."""
    m: dict[str, tuple[str, Fn]] = {
        "x_embedder.weight": ("img_in.weight", _same),
        "context_embedder.weight": ("txt_in.weight", _same),
        "time_guidance_embed.timestep_embedder.linear_1.weight": ("time_in.in_layer.weight", _same),
        "time_guidance_embed.timestep_embedder.linear_2.weight": ("time_in.out_layer.weight", _same),
        "double_stream_modulation_img.linear.weight": ("double_stream_modulation_img.lin.weight", _same),
        "double_stream_modulation_txt.linear.weight": ("double_stream_modulation_txt.lin.weight", _same),
        "single_stream_modulation.linear.weight": ("single_stream_modulation.lin.weight", _same),
        "norm_out.linear.weight": ("final_layer.adaLN_modulation.1.weight", _swap_halves),
        "proj_out.weight": ("final_layer.linear.weight", _same),
    }
    for i in range(n_double):
        ours, theirs = f"transformer_blocks.{i}.", f"double_blocks.{i}."
        for stream, attn, mlp, prefix in (("img", "", "ff", ""), ("txt", "add_", "ff_context", "added_")):
            qkv = f"{theirs}{stream}_attn.qkv.weight"
            names = ("to_q", "to_k", "to_v") if stream == "img" else ("add_q_proj", "add_k_proj", "add_v_proj")
            for j, name in enumerate(names):
                m[f"{ours}attn.{name}.weight"] = (qkv, _third(j))
            m[f"{ours}attn.norm_{prefix}q.weight"] = (f"{theirs}{stream}_attn.norm.query_norm.scale", _same)
            m[f"{ours}attn.norm_{prefix}k.weight"] = (f"{theirs}{stream}_attn.norm.key_norm.scale", _same)
            out = "to_out.0" if stream == "img" else "to_add_out"
            m[f"{ours}attn.{out}.weight"] = (f"{theirs}{stream}_attn.proj.weight", _same)
            m[f"{ours}{mlp}.linear_in.weight"] = (f"{theirs}{stream}_mlp.0.weight", _same)
            m[f"{ours}{mlp}.linear_out.weight"] = (f"{theirs}{stream}_mlp.2.weight", _same)
    for i in range(n_single):
        ours, theirs = f"single_transformer_blocks.{i}.attn.", f"single_blocks.{i}."
        m[f"{ours}to_qkv_mlp_proj.weight"] = (f"{theirs}linear1.weight", _same)
        m[f"{ours}to_out.weight"] = (f"{theirs}linear2.weight", _same)
        m[f"{ours}norm_q.weight"] = (f"{theirs}norm.query_norm.scale", _same)
        m[f"{ours}norm_k.weight"] = (f"{theirs}norm.key_norm.scale", _same)
    return m


def _action_map(n_double: int, n_single: int) -> dict[str, tuple[str, Fn]]:
    """Our ``expert.*`` name -> (their ``mixtures.action.*`` name, transform)."""
    m: dict[str, tuple[str, Fn]] = {
        "action_in.weight": ("action_encoder.weight", _same),
        "action_in.bias": ("action_encoder.bias", _same),
        "time_embed.linear_1.weight": ("time_in.in_layer.weight", _same),
        "time_embed.linear_2.weight": ("time_in.out_layer.weight", _same),
        "double_modulation.weight": ("double_stream_modulation_img.lin.weight", _same),
        "single_modulation.weight": ("single_stream_modulation.lin.weight", _same),
        "out_modulation.weight": ("head.adaLN_modulation.1.weight", _swap_halves),
        "action_out.weight": ("head.linear.weight", _same),
    }
    for i in range(n_double):
        ours, theirs = f"double_blocks.{i}.", f"double_blocks.{i}."
        m[f"{ours}to_qkv.weight"] = (f"{theirs}img_attn.qkv.weight", _same)
        m[f"{ours}norm_q.weight"] = (f"{theirs}img_attn.norm.query_norm.scale", _same)
        m[f"{ours}norm_k.weight"] = (f"{theirs}img_attn.norm.key_norm.scale", _same)
        m[f"{ours}to_out.weight"] = (f"{theirs}img_attn.proj.weight", _same)
        m[f"{ours}ff_in.weight"] = (f"{theirs}img_mlp.0.weight", _same)
        m[f"{ours}ff_out.weight"] = (f"{theirs}img_mlp.2.weight", _same)
    for i in range(n_single):
        ours, theirs = f"single_blocks.{i}.", f"single_blocks.{i}."
        m[f"{ours}to_qkv_mlp.weight"] = (f"{theirs}linear1.weight", _same)
        m[f"{ours}to_out.weight"] = (f"{theirs}linear2.weight", _same)
        m[f"{ours}norm_q.weight"] = (f"{theirs}norm.query_norm.scale", _same)
        m[f"{ours}norm_k.weight"] = (f"{theirs}norm.key_norm.scale", _same)
    return m


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: an authors' checkpoint folder holds {', '.join(AUTHORS_FILES)}")
    data = read_json_bounded(path, AUTHORS_JSON_MAX_BYTES, "an authors' checkpoint's JSON file")  # size first
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def read_authors_checkpoint(folder: str | os.PathLike) -> tuple[dict[str, dict[str, torch.Tensor]], dict, dict]:
    """``(weights {"mot", "proprio_encoder"}, config.json, dataset_stats.json)`` of a released folder.

    ``model.pth`` is loaded with ``torch.load(weights_only=True)``: PyTorch's
    restricted unpickler, which builds tensors and plain containers and refuses
    any other object; the result must be exactly the two groups of named tensors.
    """
    folder = Path(folder)
    path = folder / "model.pth"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: an authors' checkpoint folder holds {', '.join(AUTHORS_FILES)}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # the restricted loader names what it refused
        raise ValueError(f"{path}: not a plain state dict of tensors (loaded with weights_only=True): {err}") from None
    if not isinstance(state, dict) or set(state) != _GROUPS:
        got = sorted(map(str, state)) if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{path}: expected exactly the groups {sorted(_GROUPS)} (the authors' export), got {got}")
    for group, tensors in state.items():
        if not isinstance(tensors, dict):
            raise ValueError(f"{path}: group {group!r} must be a dict of tensors, got {type(tensors).__name__}")
        for key, value in tensors.items():
            if not isinstance(key, str) or not isinstance(value, torch.Tensor):
                raise ValueError(f"{path}: {group}.{key!r} is a {type(value).__name__}, not a named tensor")
    return state, _read_json(folder / "config.json"), _read_json(folder / "dataset_stats.json")


def _need(cfg: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in cfg:
        raise KeyError(f"{where}: the authors' config has no {key!r}")
    value = cfg[key]
    if key in _SIZE_FIELDS:  # a size: an int within our bound, refused by their name before anything is built
        bound = MODEL_BOUNDS[_SIZE_FIELDS[key]]
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= bound:
            raise ValueError(f"{where}: {key}={value!r} must be an int in 1..{bound} (the bound of our "
                             f"model.{_SIZE_FIELDS[key]})")
    return value


def authors_model_config(cfg: Mapping[str, Any], *, where: str = "config.json") -> dict[str, Any]:
    """Our ``ModelConfig`` fields (a dict) for their evaluation ``config.json``.

    Examples:
        >>> cfg = {"double_blocks": 5, "single_blocks": 10, "action_dim": 7, "proprio_dim": 8,
        ...        "action_hidden_dim": 1024, "action_regression": True}
        >>> m = authors_model_config(cfg)
        >>> m["keep_single"], m["head"], m["expert_style"]
        (10, 'regression', 'mirrored')
    """
    if cfg.get("backbone", "klein") != "klein":
        raise ValueError(f"{where}: backbone {cfg.get('backbone')!r} is not importable (only their FLUX.2 'klein')")
    model = {"backbone": "flux2", "pretrained": None, "keep_double": int(_need(cfg, "double_blocks", where)),
             "keep_single": int(_need(cfg, "single_blocks", where)),
             "expert_width": int(_need(cfg, "action_hidden_dim", where)), "expert_style": "mirrored",
             "action_dim": int(_need(cfg, "action_dim", where)), "state_dim": int(_need(cfg, "proprio_dim", where)),
             "chunk_size": int(_need({"action_horizon": 16, **cfg}, "action_horizon", where)),
             "rope_slots": "edit_reference"}
    if _need(cfg, "action_regression", where):
        model["head"] = "regression"
    else:  # their flow sampler: shifted sigmas, Euler steps (nowwam/policy.py klein_forward)
        model.update(head="flow", flow_steps=int(_need(cfg, "num_inference_steps", where)),
                     flow_shift=float(_need(cfg, "sigma_shift", where)))
    return model


def authors_normalizer(stats: Mapping[str, Any], *, where: str = "dataset_stats.json") -> tuple[BoundsNormalize, str]:
    """``(normaliser, data.normalizer rule)`` for their ``dataset_stats.json`` (LIBERO min-max or RoboCasa z-score)."""
    def vec(section: str, *path: str) -> torch.Tensor:
        node: Any = stats
        for p in (section, *path):
            if not isinstance(node, Mapping) or p not in node:
                raise KeyError(f"{where}: no {'.'.join((section, *path))!r}")
            node = node[p]
        return torch.tensor(node, dtype=torch.float32)

    if "state" in stats and "action" in stats:  # LIBERO (training/export.py)
        rule = "minmax_clamped"
        bounds = {ACTION_CHUNK_KEY: (vec("action", "default", "global_min"), vec("action", "default", "global_max")),
                  STATE_KEY: (vec("state", "default", "global_min"), vec("state", "default", "global_max"))}
    elif "proprio" in stats and "actions" in stats:  # RoboCasa (training/robocasa_data.py)
        rule = "zscore_clamped"
        mean, std = vec("actions", "mean"), vec("actions", "std")
        smean, sstd = vec("proprio", "mean"), vec("proprio", "std")
        keep = torch.zeros(smean.numel(), dtype=torch.bool)
        keep[[d for d in ROBOCASA_STATE_DIMS if d < smean.numel()]] = True
        # untouched state dims: bounds -1, 1 are the identity
        bounds = {ACTION_CHUNK_KEY: (mean - std, mean + std),
                  STATE_KEY: (torch.where(keep, smean - sstd, -1.0), torch.where(keep, smean + sstd, 1.0))}
    else:
        raise ValueError(f"{where}: neither the LIBERO ('state', 'action') nor the RoboCasa ('proprio', 'actions') "
                         f"layout; sections: {sorted(stats)}")
    return BoundsNormalize(bounds, **NORMALIZER_RULES[rule]), rule


def authors_state_to_nowwam(state: Mapping[str, Mapping[str, torch.Tensor]], model: NowWAM, *,
                            where: str = "model.pth") -> dict[str, torch.Tensor]:
    """Our state dict for ``model`` (a mirrored FLUX.2 NowWAM) from their ``{"mot", "proprio_encoder"}`` groups.

    Every tensor of ours is filled (the head bias, absent in theirs, with
    zeros) and every tensor of theirs is used; the duplicate registrations of
    their video blocks must equal the ``transformer.`` ones.
    """
    mot, proprio = state["mot"], state["proprio_encoder"]
    tr = model.backbone.transformer
    nd, ns = len(tr.transformer_blocks), len(tr.single_transformer_blocks)
    plan = {f"backbone.transformer.{k}": (f"mixtures.video.transformer.{s}", fn) for k, (s, fn) in _video_map(nd, ns).items()}
    plan.update({f"expert.{k}": (f"mixtures.action.{s}", fn) for k, (s, fn) in _action_map(nd, ns).items()})
    ours = model.state_dict()
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()
    for key, (src, fn) in plan.items():
        if src not in mot:
            raise KeyError(f"{where}: mot has no {src!r} (needed for {key})")
        out[key] = fn(mot[src]).to(torch.float32).contiguous()
        used.add(src)
    for name in ("weight", "bias"):
        if name not in proprio:
            raise KeyError(f"{where}: proprio_encoder has no {name!r}")
        out[f"backbone.state_proj.{name}"] = proprio[name].to(torch.float32)
    # their head has no bias; zeros of our shape (``model`` may be a meta-device shape check)
    out["expert.action_out.bias"] = torch.zeros(ours["expert.action_out.bias"].shape)
    for alias in ("double_blocks.", "single_blocks."):  # the video expert registers its blocks twice
        for k in [k for k in mot if k.startswith(f"mixtures.video.{alias}")]:
            twin = k.replace("mixtures.video.", "mixtures.video.transformer.", 1)
            if twin not in mot or not torch.equal(mot[k], mot[twin]):
                raise ValueError(f"{where}: {k} differs from {twin}")
            used.add(k)
    unused = sorted(set(mot) - used)
    if unused:
        raise ValueError(f"{where}: {len(unused)} tensor(s) of theirs have no place in the model: {unused[:8]}")
    missing, extra = sorted(set(ours) - set(out)), sorted(set(out) - set(ours))
    if missing or extra:
        raise ValueError(f"{where}: mapping does not cover the model: missing {missing[:8]}, extra {extra[:8]}")
    for key, value in out.items():
        if tuple(value.shape) != tuple(ours[key].shape):
            raise ValueError(f"{where}: {plan.get(key, (key,))[0]} has shape {tuple(value.shape)}, "
                             f"our {key} is {tuple(ours[key].shape)}")
    return out


def import_authors(source: str | os.PathLike, destination: str | os.PathLike, *, encoders: EncoderSpec,
                   backbone_config: Mapping[str, Any], encoder_dtype: str | None = AUTHORS_ENCODER_DTYPE) -> NowWAMPolicy:
    """Write a NowWAM policy folder for a checkpoint in the authors' format; returns the loaded policy.

    Args:
        source: their folder (``model.pth``, ``dataset_stats.json``, ``config.json``).
        destination: the policy folder to write (``NowWAMPolicy.save_pretrained``).
        encoders: the frozen VAE / Qwen the policy uses (their config names
            ``text_encoder`` and ``qwen_hidden_layers``; the VAE is passed to
            their policy separately); ``text_hidden_layers`` must match theirs.
        backbone_config: diffusers ``Flux2Transformer2DModel`` config of the
            video transformer (e.g. FLUX.2-klein-base-4B's
            ``transformer/config.json``); ``num_layers`` / ``num_single_layers``
            are set from their ``double_blocks`` / ``single_blocks``.
        encoder_dtype: the encoders' weight dtype (:data:`~nowwam.policy_folder.spec.ENCODER_DTYPES`); the
            default is theirs, bf16; None keeps ``encoders.dtype``.
    """
    if encoder_dtype is not None:
        if encoder_dtype not in ENCODER_DTYPES:
            raise ValueError(f"import_authors: encoder_dtype must be one of {sorted(ENCODER_DTYPES)} or None, "
                             f"got {encoder_dtype!r}")
        encoders = dataclasses.replace(encoders, dtype=encoder_dtype)
    state, cfg, stats = read_authors_checkpoint(source)
    where = str(Path(source) / "config.json")
    layers = cfg.get("qwen_hidden_layers")
    if layers is not None and tuple(layers) != tuple(encoders.text_hidden_layers):
        raise ValueError(f"{where}: their text features are Qwen layers {list(layers)}, the encoder spec's "
                         f"{list(encoders.text_hidden_layers)}")
    model_cfg = authors_model_config(cfg, where=where)
    arch = {**dict(backbone_config), "num_layers": model_cfg["keep_double"], "num_single_layers": model_cfg["keep_single"]}
    check_model_sizes(model_cfg, arch, where=f"{where} with the transformer config given")
    build_cfg = {**model_cfg, "expert_init": "random"}
    with torch.device("meta"):  # shapes only: every tensor of theirs is checked before memory is spent
        shapes = NowWAM.from_config(build_cfg, backbone_config=arch)
    weights = authors_state_to_nowwam(state, shapes, where=str(Path(source) / "model.pth"))
    model = NowWAM.from_config(build_cfg, backbone_config=arch)  # no larger than the checkpoint: it fits every tensor
    model.load_state_dict(weights)
    norm, rule = authors_normalizer(stats, where=str(Path(source) / "dataset_stats.json"))
    data = {"normalizer": rule, "image_size": encoders.image_size, "chat_template": encoders.use_chat_template,
            "encoder_dtype": encoders.dtype}
    if rule == "zscore_clamped":
        data["state_norm_dims"] = list(ROBOCASA_STATE_DIMS)
    config = {"model": model_cfg, "data": data,
              "eval": {**AUTHORS_EVAL, "chunk_execute": int(cfg.get("replan_steps", model_cfg["chunk_size"]))}}
    gripper = "unit" if model_cfg["action_dim"] == 7 else None  # their LIBERO eval sends sign(-(2a - 1))
    random_parts = random_encoders(encoders)
    trained_on = {"imported from": f"{Path(source).name} (the authors' format, github xmz111/NowWAM)"}
    if random_parts:
        trained_on["encoders"] = _random_note(random_parts)
    policy = NowWAMPolicy.from_parts(model, config, encoders, norm, gripper=gripper,
                                     card={"imported_from": {"format": "authors (github xmz111/NowWAM)",
                                                             "source": Path(source).name},
                                           "trained_on": trained_on})
    _check_encoders_fit(policy, weights, encoders, where)  # before writing: a folder that fails its first call
    policy.save_pretrained(destination)
    if random_parts:
        logger.warning("%s: %s", destination, _random_note(random_parts))
    logger.info("imported %s -> %s (%d tensors)", source, destination, len(weights))
    return NowWAMPolicy.from_pretrained(destination)


def random_encoders(encoders: EncoderSpec) -> list[str]:
    """The frozen parts ``encoders`` leaves to the seeded tiny random encoder (``"vae"``, ``"text_encoder"``)."""
    return [name for name in ("vae", "text_encoder") if getattr(encoders, name) is None]


def _random_note(parts: list[str]) -> str:
    names = " and ".join({"vae": "VAE", "text_encoder": "text encoder"}[p] for p in parts)
    return (f"RANDOM {names}: the seeded tiny random encoder(s), not the ones the checkpoint was trained with; "
            "its actions are not the authors' policy's")


def _check_encoders_fit(policy: NowWAMPolicy, weights: Mapping[str, torch.Tensor], encoders: EncoderSpec,
                        where: str) -> None:
    """Refuse encoders whose feature sizes are not the ones the checkpoint's transformer reads."""
    text = next(m for m in policy.module if isinstance(m, TextEncoderModule)).encoder
    image = next(m for m in policy.module if isinstance(m, LatentEncoderModule)).encoder
    wants = {"text_encoder": (text.embed_dim, weights["backbone.transformer.context_embedder.weight"].shape[1],
                              "text features", "--text-encoder (a Qwen3 hub id or folder)"),
             "vae": (image.out_channels, weights["backbone.transformer.x_embedder.weight"].shape[1],
                     "latent channels", "--vae (the FLUX.2 VAE: a hub id or folder)")}
    bad = {name: w for name, w in wants.items() if w[0] != w[1]}
    if bad:
        problems = "; ".join(
            f"the {'tiny random encoder' if getattr(encoders, name) is None else repr(getattr(encoders, name))} "
            f"({name}) gives {got} {what}, the checkpoint reads {want}" for name, (got, want, what, _) in bad.items())
        flags = " and ".join(w[3] for w in bad.values())
        raise ValueError(f"{where}: the encoders do not fit the checkpoint: {problems}. Pass the encoders it was "
                         f"trained with (EncoderSpec(vae=..., text_encoder=...); on the command line {flags})")


def main(argv: list[str] | None = None) -> int:
    """``python -m nowwam.policy_folder.import_authors SOURCE DEST --transformer-config ... --vae ...``.

    ``--vae`` and a text encoder (``--text-encoder``, or their config's
    ``text_encoder``) are required: without them the folder would hold random
    encoders its transformer cannot read (exit 2, naming the flags).
    """
    import argparse

    p = argparse.ArgumentParser(description="Import an authors' released NowWAM checkpoint into a policy folder.")
    p.add_argument("source", help="their folder: model.pth, dataset_stats.json, config.json")
    p.add_argument("destination", help="the policy folder to write")
    p.add_argument("--transformer-config", required=True,
                   help="diffusers config.json of the FLUX.2-klein-base-4B transformer (layer counts are taken from theirs)")
    p.add_argument("--vae", default=None,
                   help="FLUX.2 VAE the checkpoint was trained with (hub id or folder; required)")
    p.add_argument("--text-encoder", default=None,
                   help="Qwen3 text encoder (hub id or folder; default: their config's text_encoder, required when "
                        "it names none)")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--encoder-dtype", choices=sorted(ENCODER_DTYPES), default=AUTHORS_ENCODER_DTYPE,
                   help="weight dtype of the VAE and the text encoder (default: theirs, bf16)")
    args = p.parse_args(argv)
    cfg = _read_json(Path(args.source) / "config.json")
    text_encoder = args.text_encoder or cfg.get("text_encoder")
    # without them the folder would hold tiny random encoders and fail on its first call: refused, by flag
    missing = [flag for flag, value in (("--vae", args.vae), ("--text-encoder", text_encoder)) if not value]
    if missing:
        default = (f"; {Path(args.source) / 'config.json'} names no 'text_encoder' to default to"
                   if "--text-encoder" in missing else "")
        p.error(f"{' and '.join(missing)} required: the checkpoint's transformer reads the latents of the FLUX.2 VAE "
                f"and the features of the Qwen3 text encoder it was trained with (hub ids or folders){default}")
    spec = EncoderSpec(image_size=args.image_size, vae=args.vae, text_encoder=text_encoder,
                       text_hidden_layers=tuple(cfg.get("qwen_hidden_layers", (9, 18, 27))),
                       text_max_length=cfg.get("qwen_context_len"), use_chat_template=True, dtype=args.encoder_dtype)
    import_authors(args.source, args.destination, encoders=spec, backbone_config=_read_json(Path(args.transformer_config)),
                   encoder_dtype=None)  # the spec's, from --encoder-dtype
    print(f"policy folder written: {args.destination}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
