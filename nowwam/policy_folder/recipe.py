"""The recipe fields a trained policy expects at inference, derived from what is actually built.

:data:`POLICY_FIELDS` lists the config fields that change what a *trained*
policy expects (the image size, the chunk, the normaliser rules, ...). A
policy folder's ``config.json`` stores a copy of them for readers, but a
loader never trusts that copy: :func:`derive_recipe` reads every field from
the parts the policy is assembled from (the model config it builds, the
encoder spec it builds, the normaliser and gripper convention it applies),
and :func:`check_recipe` compares a caller's expectations with that.

Examples:
    >>> spec = {"image_size": 32, "use_chat_template": False}
    >>> recipe = derive_recipe({"model": {"chunk_size": 4}, "data": {}}, spec)
    >>> recipe["data.image_size"], recipe["model.chunk_size"], recipe["data.gripper"]
    (32, 4, None)
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["POLICY_FIELDS", "RecipeMismatchError", "check_recipe", "derive_recipe"]

#: fields that change what a trained policy expects (stored in the policy folder, checked on load)
POLICY_FIELDS: tuple[str, ...] = (
    "model.backbone", "model.head", "model.expert_style", "model.rope_slots", "model.chunk_size",
    "model.action_dim", "model.state_dim", "data.chat_template", "data.normalizer", "data.image_size",
    "data.render_reflections",
)

#: the library defaults of the policy fields (a config written before a field existed used them)
_DEFAULTS: dict[str, Any] = {
    "model.backbone": "flux2", "model.head": "regression", "model.expert_style": "generic",
    "model.rope_slots": "sequence", "model.chunk_size": 16, "model.action_dim": 7, "model.state_dim": 8,
    "data.chat_template": False, "data.normalizer": "minmax", "data.image_size": 224, "data.render_reflections": True,
}


class RecipeMismatchError(ValueError):
    """A policy is used with a recipe field that differs from the one it was trained with."""


def derive_recipe(config: Mapping[str, Any], encoders: Any, gripper: str | None = None) -> dict[str, Any]:
    """The :data:`POLICY_FIELDS` of the policy built from ``config`` + ``encoders`` (+ its gripper convention).

    ``config`` is the experiment config as a dict (``ExperimentConfig.to_dict()``);
    ``encoders`` an :class:`~nowwam.policy_folder.EncoderSpec` or its dict: the
    image size and chat template come from it, since that is what the built
    encoders use.
    """
    def section(name: str) -> Mapping[str, Any]:
        value = config.get(name) or {}
        return value if isinstance(value, Mapping) else {}

    out = {}
    for f in POLICY_FIELDS:
        sec, name = f.split(".")
        out[f] = section(sec).get(name, _DEFAULTS[f])
    enc = encoders if isinstance(encoders, Mapping) else vars(encoders)
    out["data.image_size"] = enc.get("image_size", 224)
    out["data.chat_template"] = bool(enc.get("use_chat_template", False))
    out["data.gripper"] = gripper
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def check_recipe(stored: Mapping[str, Any], requested: Mapping[str, Any] | None, *,
                 where: str = "policy bundle") -> None:
    """Raise :class:`RecipeMismatchError` naming every requested field that differs from the stored one.

    ``None`` values in ``requested`` are ignored.

    Examples:
        >>> check_recipe({"data.image_size": 224}, {"data.image_size": 224})
        >>> check_recipe({"data.image_size": 224}, {"data.image_size": 64})
        Traceback (most recent call last):
        ...
        nowwam.policy_folder.recipe.RecipeMismatchError: the policy bundle was trained with data.image_size=224 but 64 was requested; drop the option to use the trained value
    """
    # a value stored under an option's old name (a folder of an older version) is the same value
    diffs = [f"{k}={stored[k]!r} but {v!r} was requested" for k, v in (requested or {}).items()
             if v is not None and k in stored and _norm(_current_name(k, stored[k])) != _norm(_current_name(k, v))]
    if diffs:
        raise RecipeMismatchError(f"the {where} was trained with " + "; ".join(diffs)
                                  + "; drop the option to use the trained value")


def _current_name(field: str, value: Any) -> Any:
    """``value`` under its current name when it is a renamed option's old name (quiet: no warning)."""
    from nowwam.data.normalize import RENAMED_NORMALIZERS
    from nowwam.modules.backbones.flux2 import RENAMED_ROPE_SLOTS

    renamed = {"data.normalizer": RENAMED_NORMALIZERS, "model.rope_slots": RENAMED_ROPE_SLOTS}.get(field, {})
    return renamed.get(value, value) if isinstance(value, str) else value


def _norm(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v
