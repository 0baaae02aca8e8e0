"""The one policy document: what ``config.json`` (policy folder) and ``policy.json`` (run folder) hold.

Both files hold the same JSON document, written by :func:`policy_document`
and read back, checked, by :func:`read_document`::

    {"format": "nowwam-policy", "version": 2,
     "config":   {...},          # the experiment config (ExperimentConfig.to_dict())
     "encoders": {...},          # EncoderSpec: frozen parts by hub id ("org/name@rev"), "." (in the folder) or null
     "backbone": {"config": {...}} | null,   # the (pruned) transformer's architecture: built without its files
     "gripper":  {"convention": "unit", "index": 6} | null,
     "recipe":   {...},          # a copy of the derived recipe fields, for readers; loaders re-derive it
     "card":     {...}}          # what it was trained on and its evaluation table (the model card's content)

A run folder's ``policy.json`` takes its weights from ``checkpoints/``; a
policy folder's ``config.json`` sits beside ``model.safetensors`` and
``normalizer.json``. One function assembles a policy from either
(:func:`nowwam.policy_folder.assemble.assemble_policy`).
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from nowwam.data.gripper import check_gripper_convention
from nowwam.policy_folder.recipe import derive_recipe
from nowwam.policy_folder.spec import EncoderSpec

__all__ = ["POLICY_FORMAT", "FORMAT_VERSION", "policy_document", "read_document", "normalize_gripper"]

POLICY_FORMAT = "nowwam-policy"
#: 1: exported folders before the one format (absolute local paths, no backbone architecture); 2: portable
FORMAT_VERSION = 2
#: the largest config document read (a real one is a few kB)
_MAX_BYTES = 4 << 20


def normalize_gripper(gripper: Mapping[str, Any] | str | None, *, where: str = "gripper") -> dict[str, Any] | None:
    """``{"convention", "index"}`` from a dataset's record, a convention name, or None (no mapping).

    Examples:
        >>> normalize_gripper("unit"), normalize_gripper({"convention": None})
        ({'convention': 'unit', 'index': -1}, None)
    """
    if gripper is None:
        return None
    if isinstance(gripper, str):
        gripper = {"convention": gripper, "index": -1}
    if not isinstance(gripper, Mapping):
        raise ValueError(f"{where} must be a dict {{'convention', 'index'}} or null, got {gripper!r}")
    convention = gripper.get("convention")
    if convention is None:
        return None
    try:
        check_gripper_convention(convention)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    index = gripper.get("index", -1)
    if isinstance(index, bool) or not isinstance(index, int) or not -4096 <= index < 4096:
        raise ValueError(f"{where}.index must be an int (the gripper's action dim), got {index!r}")
    return {"convention": convention, "index": index}


def policy_document(config: Mapping[str, Any], encoders: EncoderSpec, gripper: Mapping[str, Any] | str | None = None,
                    *, backbone_config: Mapping[str, Any] | None = None,
                    card: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The document a policy is stored as (see the module docstring).

    Examples:
        >>> doc = policy_document({"model": {"chunk_size": 4}, "data": {}}, EncoderSpec(image_size=32), "pm1")
        >>> doc["format"], doc["recipe"]["model.chunk_size"], doc["gripper"]
        ('nowwam-policy', 4, {'convention': 'pm1', 'index': -1})
    """
    grip = normalize_gripper(gripper)
    return {"format": POLICY_FORMAT, "version": FORMAT_VERSION, "config": dict(config), "encoders": encoders.to_dict(),
            "backbone": None if backbone_config is None else {"config": dict(backbone_config)},
            "gripper": grip, "recipe": derive_recipe(config, encoders, grip and grip["convention"]),
            "card": dict(card or {})}


def read_document(path: str | os.PathLike, *, legacy_run: bool = False) -> dict[str, Any]:
    """Read and check a policy document; every error names ``path``.

    Args:
        path: a policy folder's ``config.json`` or a run folder's ``policy.json``.
        legacy_run: accept a ``policy.json`` written before the format had a
            name (run folders of earlier versions).

    Returns:
        The document with ``encoders`` as an :class:`EncoderSpec` and ``gripper`` normalised.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > _MAX_BYTES:
            raise ValueError(f"{path} is {size} bytes, more than a policy document's {_MAX_BYTES}")
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a readable policy document: {err}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path} holds a {type(doc).__name__}, not a policy document")
    if doc.get("format") is None and legacy_run:
        doc = {**doc, "format": POLICY_FORMAT, "version": 1}
    if doc.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r} is not {POLICY_FORMAT!r}")
    version = doc.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{path}: format version {version!r} is not a positive int")
    if version > FORMAT_VERSION:
        raise ValueError(f"{path}: format version {version} is newer than this library's ({FORMAT_VERSION})")
    config = doc.get("config")
    if not isinstance(config, dict) or not isinstance(config.get("model", {}), dict):
        raise ValueError(f"{path}: 'config' must be the experiment config (a dict with a 'model' dict)")
    for name in ("data", "eval"):
        if not isinstance(config.get(name, {}), dict):
            raise ValueError(f"{path}: config.{name} must be a dict")
    if "encoders" not in doc:
        raise ValueError(f"{path} has no 'encoders' entry")
    backbone = doc.get("backbone")
    if backbone is not None and not (isinstance(backbone, dict) and isinstance(backbone.get("config"), dict)):
        raise ValueError(f"{path}: 'backbone' must be null or {{'config': {{...}}}}")
    card = doc.get("card", {})
    if not isinstance(card, dict):
        raise ValueError(f"{path}: 'card' must be a dict")
    return {**doc, "version": version, "encoders": EncoderSpec.from_dict(doc["encoders"], where=f"{path}: encoders"),
            "gripper": normalize_gripper(doc.get("gripper"), where=f"{path}: gripper"), "card": card}
