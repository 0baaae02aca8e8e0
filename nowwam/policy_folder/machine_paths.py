"""Keep the saving machine's paths out of a policy folder: it is meant to be sent, pushed and shared.

A trained policy's config holds where it was trained (``train.out_dir``), and a
frozen part saved by diffusers / transformers records where it was loaded from
(``vae/config.json``'s ``_name_or_path``). Neither changes what the policy does;
both tell whoever receives the folder about your disk (user names, mount
points). :func:`shareable_config` and :func:`shareable_part_file` drop them
before anything is written.
"""
from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

__all__ = ["is_machine_path", "shareable_config", "shareable_part_file"]

_WINDOWS_DRIVE = re.compile(r"^[A-Za-z]:[\\/]")
#: keys diffusers and transformers write into a saved part's JSON files: the folder it was loaded from
_LOADED_FROM_KEYS = ("_name_or_path", "name_or_path")


def is_machine_path(value: Any) -> bool:
    """Whether ``value`` is a string naming a place on this machine's disk (absolute, ``~``, a drive).

    Examples:
        >>> is_machine_path("/home/me/runs/a"), is_machine_path("~/x"), is_machine_path("C:\\\\runs")
        (True, True, True)
        >>> is_machine_path("outputs/run"), is_machine_path("org/name"), is_machine_path(3)
        (False, False, False)
    """
    return isinstance(value, str) and (os.path.isabs(value) or value.startswith("~")
                                       or bool(_WINDOWS_DRIVE.match(value)))


def shareable_config(config: Any) -> Any:
    """``config`` with every machine path replaced by its last component (``/home/me/runs/libero`` -> ``libero``).

    The last component keeps the run's name, which the model card shows, and
    is still a valid value for a path field.

    Examples:
        >>> shareable_config({"train": {"out_dir": "/home/me/runs/libero", "steps": 3}, "data": ["~/d", "rel/d"]})
        {'train': {'out_dir': 'libero', 'steps': 3}, 'data': ['d', 'rel/d']}
    """
    if isinstance(config, Mapping):
        return {key: shareable_config(value) for key, value in config.items()}
    if isinstance(config, (list, tuple)):
        return [shareable_config(value) for value in config]
    if is_machine_path(config):
        return PurePath(config.replace("\\", "/")).name
    return config


def shareable_part_file(name: str, data: bytes) -> bytes:
    """A frozen part's file as stored: a JSON file loses the keys naming where the part was loaded from.

    Only a local origin is dropped (a hub id stays, it names the release);
    anything that is not a JSON object is returned unchanged.

    Examples:
        >>> shareable_part_file("config.json", b'{"_name_or_path": "/home/me/flux/vae", "in_channels": 3}')
        b'{\\n  "in_channels": 3\\n}'
        >>> shareable_part_file("config.json", b'{"_name_or_path": "org/name"}') == b'{"_name_or_path": "org/name"}'
        True
    """
    if not name.endswith(".json"):
        return data
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return data
    if not isinstance(doc, dict) or not any(is_machine_path(doc.get(key)) or _is_relative_local(doc.get(key))
                                            for key in _LOADED_FROM_KEYS):
        return data
    kept = {k: v for k, v in doc.items()
            if not (k in _LOADED_FROM_KEYS and (is_machine_path(v) or _is_relative_local(v)))}
    return json.dumps(kept, indent=2, sort_keys=False).encode("utf-8")


def _is_relative_local(value: Any) -> bool:
    """A relative path that exists here (``./stack/vae``): local too, though not absolute."""
    return isinstance(value, str) and bool(value) and (value.startswith(".") or os.path.exists(value))
