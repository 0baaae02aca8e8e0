"""The one function that assembles a policy from its document, weights and normaliser, checking before allocating.

Order of the checks, so that a hostile or broken folder fails by name before
memory is spent on it:

1. the model config's sizes are bounded (:func:`~nowwam.modules.model.check_model_sizes`);
2. the model is built on the ``meta`` device (no memory) and its tensor names
   and shapes are compared with the weights' (for ``model.safetensors``: its
   header, read without loading a tensor);
3. the normaliser's statistics fit the model's action and state sizes;
4. only then the encoders and the model are built and the weights loaded.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from nowwam.data.gripper import GripperToEnv
from nowwam.data.normalize import NORMALIZER_RULES, BoundsNormalize
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_KEY, STATE_KEY
from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
from nowwam.modules.model import NowWAM, check_model_sizes
from nowwam.modules.policy import NowWAMActor
from nowwam.policy_folder.recipe import check_recipe, derive_recipe

__all__ = ["assemble_policy", "safetensors_shapes", "WeightsMismatchError"]

logger = logging.getLogger(__name__)


class WeightsMismatchError(ValueError):
    """Stored weights that do not fit the model their config describes."""


def safetensors_shapes(path: str | os.PathLike) -> dict[str, tuple[int, ...]]:
    """Every tensor's shape as the file's header states it (no tensor is read); errors name ``path``."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as err:  # safetensors raises its own error types for a truncated or bad header
        raise WeightsMismatchError(f"{path} is not a readable safetensors file: {err}") from None


def _compare(expected: Mapping[str, tuple[int, ...]], stored: Mapping[str, tuple[int, ...]], where: str,
             described_by: str, show: int = 5) -> None:
    missing = [k for k in expected if k not in stored]
    unexpected = [k for k in stored if k not in expected]
    shapes = [f"{k}: {stored[k]} stored, {expected[k]} in the model" for k in expected
              if k in stored and tuple(stored[k]) != tuple(expected[k])]
    problems = []
    for what, items in (("missing", missing), ("unexpected", unexpected), ("of another shape", shapes)):
        if items:
            more = f" (+{len(items) - show} more)" if len(items) > show else ""
            problems.append(f"{len(items)} weight(s) {what}: {'; '.join(items[:show])}{more}")
    if problems:
        raise WeightsMismatchError(f"the weights in {where} do not fit the model {described_by} describes "
                                   "(checked before building it):\n  " + "\n  ".join(problems))


def _check_normalizer(norm: BoundsNormalize, model_cfg: Mapping[str, Any], where: str) -> None:
    sizes = {ACTION_CHUNK_KEY: model_cfg.get("action_dim", 7), ACTION_KEY: model_cfg.get("action_dim", 7),
             STATE_KEY: model_cfg.get("state_dim", 8)}
    for i, key in enumerate(norm.keys):
        if key in sizes and getattr(norm, f"low_{i}").numel() != sizes[key]:
            raise ValueError(f"{where}: the statistics of {key!r} have {getattr(norm, f'low_{i}').numel()} dims but "
                             f"the model's is {sizes[key]}")


def _normalizer_rule(norm: BoundsNormalize | None, stated: Any, where: str) -> Any:
    """The ``data.normalizer`` rule the loaded normaliser applies (checked against the config's)."""
    if norm is None:
        return stated
    applied = {"clamp": norm.clamp, "constant": norm.constant, "eps": norm.eps}
    matching = [name for name, rule in NORMALIZER_RULES.items() if rule == applied]
    if stated in matching:
        return stated
    if matching:
        raise ValueError(f"{where}: the normaliser applies the {' / '.join(matching)!s} rules but the config says "
                         f"data.normalizer={stated!r}")
    return f"custom {applied}"


def assemble_policy(
    document: Mapping[str, Any],
    weights: str | os.PathLike | Mapping[str, torch.Tensor],
    normalizer: Mapping[str, Any] | BoundsNormalize | None,
    *,
    cls: type,
    folder: str | os.PathLike | None,
    where: str,
    seed: int = 0,
    device: torch.device | str | None = None,
    expect: Mapping[str, Any] | None = None,
    expect_where: str | None = None,
    precision: str = "fp32",
):
    """``cls(image encoder, text encoder, NowWAMActor[, GripperToEnv])`` from a checked document.

    Args:
        document: :func:`~nowwam.policy_folder.document.read_document`'s output.
        weights: a ``model.safetensors`` path (its header is checked before
            anything is built) or a state dict (a run folder's checkpoint).
        normalizer: ``normalizer.json``'s content, a normaliser, or None.
        cls: the policy class (a ``TensorDictSequential``).
        folder: the policy folder relative parts resolve against (None: a run folder, paths as given).
        where: the document's path, named in errors.
        seed: seed of the action head's noise generator.
        device: where to put the policy.
        expect: recipe fields the caller will use, checked (before anything is
            built) against the recipe derived from the parts
            (:class:`~nowwam.policy_folder.RecipeMismatchError`).
        expect_where: how that error names the policy (default: ``where``).
        precision: the actor's inference precision (:data:`~nowwam.modules.precision.PRECISIONS`).
    """
    # absolute at once: a relative folder joined to a relative part ("./" -> "run/policy/run/policy/vae") doubled
    folder = None if folder is None else Path(os.path.abspath(folder))
    config = document["config"]
    model_cfg = dict(config.get("model", {}))
    backbone_cfg = (document.get("backbone") or {}).get("config")
    check_model_sizes(model_cfg, backbone_cfg, where=where)
    spec = document["encoders"]
    gripper = document.get("gripper")
    # inference builds: random expert init and no checkpointing, every weight is loaded over them
    build_cfg = {**model_cfg, "expert_init": "random", "gradient_checkpointing": False}
    stored_path = None if isinstance(weights, Mapping) else Path(weights)
    if isinstance(normalizer, BoundsNormalize) or normalizer is None:
        norm = normalizer
    else:
        norm = BoundsNormalize.from_json(normalizer, where=str(Path(folder or ".") / "normalizer.json"))
    norm_where = str(Path(folder) / "normalizer.json") if folder is not None else f"the normaliser of {where}"
    if norm is not None:
        _check_normalizer(norm, model_cfg, norm_where)
    recipe = derive_recipe(config, spec, gripper and gripper["convention"])
    recipe["data.normalizer"] = _normalizer_rule(norm, recipe["data.normalizer"], norm_where)
    check_recipe(recipe, expect, where=expect_where or f"policy in {where}")

    image = text = None
    text_dim = None
    if backbone_cfg is None and model_cfg.get("pretrained") is None:
        image, text = spec.build(folder)  # the tiny backbone takes the text encoder's width
        text_dim = text.embed_dim
    if backbone_cfg is not None or model_cfg.get("pretrained") is None:
        with torch.device("meta"):  # shapes only: no memory, whatever the config asks for
            expected = {k: tuple(v.shape) for k, v in
                        NowWAM.from_config(build_cfg, text_dim=text_dim, backbone_config=backbone_cfg)
                        .state_dict().items()}
        stored = (safetensors_shapes(stored_path) if stored_path is not None
                  else {k: tuple(v.shape) for k, v in weights.items()})
        _compare(expected, stored, str(stored_path or where), where)
    if image is None:
        image, text = spec.build(folder)
    model = NowWAM.from_config(build_cfg, text_dim=text_dim, backbone_config=backbone_cfg)
    if stored_path is not None:
        from safetensors.torch import load_file

        weights = load_file(str(stored_path))
    _compare({k: tuple(v.shape) for k, v in model.state_dict().items()},
             {k: tuple(v.shape) for k, v in weights.items()}, str(stored_path or where), where)
    model.load_state_dict(dict(weights))
    model.eval()
    actor = NowWAMActor(model, normalizer=norm, generator=torch.Generator().manual_seed(seed), precision=precision)
    modules = [LatentEncoderModule(image, size=spec.image_size), TextEncoderModule(text), actor]
    if gripper is not None:  # the simulator gets exactly -1 / +1 whatever the training data's convention
        modules.append(GripperToEnv(gripper["convention"], gripper_index=gripper["index"]))
    policy = cls(*modules)
    if device is not None:
        policy = policy.to(device)
    policy.recipe, policy.config, policy.encoders, policy.gripper = recipe, dict(config), spec, gripper
    policy.card = dict(document.get("card") or {})
    return policy
