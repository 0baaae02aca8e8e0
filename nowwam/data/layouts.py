"""Feature-name maps (layouts) of the common LIBERO datasets, and a CLI form for your own.

A key map sends a dataset's feature names to nowwam keys. The named layouts:

* ``"physical-intelligence"``: LeRobot LIBERO sets as published by
  physical-intelligence (``image``, ``wrist_image``, ``state``, ``actions``;
  PNG images in the parquet).
* ``"lerobot"`` (alias ``"fast-wam"``): the LeRobot naming used by current
  LeRobot datasets and Fast-WAM (``observation.images.image``,
  ``observation.images.wrist_image``, ``observation.state``, ``action``;
  cameras as mp4 video).
* ``"libero-hdf5"``: the raw LIBERO HDF5 demos (``obs/agentview_rgb``, ...).

On the command line a map is written ``feature=key,feature=key`` with nowwam
keys in dotted form (see :func:`parse_key_map`).
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

from tensordict.utils import NestedKey

from nowwam.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY

__all__ = [
    "PHYSICAL_INTELLIGENCE_LAYOUT",
    "LEROBOT_LAYOUT",
    "LIBERO_HDF5_LAYOUT",
    "LAYOUTS",
    "get_layout",
    "guess_layout",
    "layout_for_features",
    "parse_key_map",
]

#: physical-intelligence LeRobot LIBERO feature names -> nowwam keys.
PHYSICAL_INTELLIGENCE_LAYOUT: dict[str, NestedKey] = {
    "image": IMAGE_KEY,
    "wrist_image": WRIST_IMAGE_KEY,
    "state": STATE_KEY,
    "actions": ACTION_KEY,
}

#: LeRobot / Fast-WAM feature names -> nowwam keys.
LEROBOT_LAYOUT: dict[str, NestedKey] = {
    "observation.images.image": IMAGE_KEY,
    "observation.images.wrist_image": WRIST_IMAGE_KEY,
    "observation.state": STATE_KEY,
    "action": ACTION_KEY,
}

#: Raw LIBERO HDF5 path (relative to ``data/demo_i``) -> nowwam key; the three
#: state paths are concatenated in this order (ee_pos 3, ee_ori 3, gripper 2).
LIBERO_HDF5_LAYOUT: dict[str, NestedKey] = {
    "obs/agentview_rgb": IMAGE_KEY,
    "obs/eye_in_hand_rgb": WRIST_IMAGE_KEY,
    "obs/ee_pos": STATE_KEY,
    "obs/ee_ori": STATE_KEY,
    "obs/gripper_states": STATE_KEY,
    "actions": ACTION_KEY,
}

#: name -> layout.
LAYOUTS: dict[str, dict[str, NestedKey]] = {
    "physical-intelligence": PHYSICAL_INTELLIGENCE_LAYOUT,
    "lerobot": LEROBOT_LAYOUT,
    "fast-wam": LEROBOT_LAYOUT,
    "libero-hdf5": LIBERO_HDF5_LAYOUT,
}


def get_layout(name: str) -> dict[str, NestedKey]:
    """A copy of the named layout.

    Examples:
        >>> get_layout("lerobot")["action"]
        'action'
    """
    if name not in LAYOUTS:
        raise ValueError(f"unknown layout {name!r}; expected one of {sorted(LAYOUTS)}.")
    return dict(LAYOUTS[name])


def _key(text: str) -> NestedKey:
    parts = tuple(p for p in text.strip().split("."))
    if not all(parts):
        raise ValueError(f"bad nowwam key {text!r} in a feature map (write nested keys dotted, e.g. observation.image).")
    return parts[0] if len(parts) == 1 else parts


def parse_key_map(text: str | Mapping[str, NestedKey]) -> dict[str, NestedKey]:
    """Parse ``"feature=key,feature=key"`` (or pass a mapping through).

    Feature names may contain dots (``observation.images.image``); the text
    after the *last* ``=`` of an item is the nowwam key, dotted for nested
    keys. A layout name (``"lerobot"``) stands for that layout.

    Examples:
        >>> parse_key_map("observation.images.top=observation.image,action=action")
        {'observation.images.top': ('observation', 'image'), 'action': 'action'}
        >>> parse_key_map("physical-intelligence")["actions"]
        'action'
    """
    if isinstance(text, Mapping):
        return dict(text)
    text = text.strip()
    if text in LAYOUTS:
        return get_layout(text)
    out: dict[str, NestedKey] = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        if "=" not in item:
            raise ValueError(f"bad feature map item {item!r} in {text!r}: expected feature=key (e.g. actions=action), "
                             f"or a layout name: {sorted(LAYOUTS)}.")
        feature, key = item.rsplit("=", 1)
        if not feature.strip():
            raise ValueError(f"bad feature map item {item!r}: empty feature name.")
        if feature.strip() in out:
            raise ValueError(f"feature {feature.strip()!r} appears twice in the feature map {text!r}.")
        out[feature.strip()] = _key(key)
    if not out:
        raise ValueError(f"empty feature map {text!r}.")
    return out


def layout_for_features(features, where: str = "dataset") -> dict[str, NestedKey]:
    """The named layout a LeRobot dataset with these feature names has (physical-intelligence first).

    A dataset in LeRobot's own naming (``action``, ``observation.state``,
    ``observation.images.image`` / ``wrist_image``) that lacks one of those
    gets the ``"lerobot"`` layout restricted to the features it has, provided
    it has ``action`` and every camera it holds is one the layout names (a
    camera is never dropped silently); anything else is refused, naming the
    features and how to map them.

    Examples:
        >>> sorted(layout_for_features(["observation.images.image", "observation.state", "action", "timestamp"]))
        ['action', 'observation.images.image', 'observation.state']
        >>> layout_for_features(["image", "wrist_image", "state", "actions"])["actions"]
        'action'
    """
    features = set(features)
    for name in ("physical-intelligence", "lerobot"):
        if set(LAYOUTS[name]) <= features:
            return get_layout(name)
    partial = {f: k for f, k in LEROBOT_LAYOUT.items() if f in features}
    cameras = {f for f in features if f.startswith("observation.images.")}
    if "action" in partial and len(partial) > 1 and cameras <= set(partial):
        return partial
    raise ValueError(
        f"dataset {where}: its features {sorted(features)} match no named layout "
        f"({', '.join(f'{n}: {sorted(LAYOUTS[n])}' for n in ('physical-intelligence', 'lerobot'))}); pass a feature map, "
        "e.g. --features 'observation.images.top=observation.image,observation.state=observation.state,action=action'."
    )


def guess_layout(root: str | os.PathLike) -> dict[str, NestedKey]:
    """:func:`layout_for_features` of the features a LeRobot dataset's ``meta/info.json`` lists.

    Examples:
        >>> import tempfile, pathlib, json
        >>> d = pathlib.Path(tempfile.mkdtemp()); (d / "meta").mkdir()
        >>> _ = (d / "meta" / "info.json").write_text(json.dumps({"features": {
        ...     "observation.images.image": {}, "observation.state": {}, "action": {}}}))
        >>> sorted(guess_layout(d))
        ['action', 'observation.images.image', 'observation.state']
    """
    path = Path(root) / "meta" / "info.json"
    try:
        features = set(json.loads(path.read_text()).get("features", {}))
    except (OSError, json.JSONDecodeError, AttributeError) as err:
        raise ValueError(f"cannot read the features of {path}: {err}") from err
    return layout_for_features(features, str(root))
