"""What an evaluation's results depend on besides the episode: env options, chunking, policy.

Every record stores the run's *setup*; resuming compares it with the setup of
the new call, so a re-run after a changed flag (another image size, step limit,
render option...) never silently skips episodes and reprints a stale table.
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["SetupMismatchError", "changed_episodes", "run_setup", "setup_changes"]


class SetupMismatchError(ValueError):
    """Recorded episodes were run with another setup than the one asked for."""


def _canonical(value: Any) -> Any:
    # a JSON-able, order-independent form (dataclasses such as RenderOptions by their fields)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _canonical(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return {"type": type(value).__name__, **fields}
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return repr(value)


#: env options that say where this machine keeps files, not what an episode is: left out of the setup, so
#: that records name no local path and a run resumes from another folder
MACHINE_LOCAL_OPTIONS = ("stand_in_cache",)


def run_setup(
    env_options: Mapping[str, Any] | None = None,
    *,
    chunk_size: int | None = None,
    execute: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The setup stored in each record.

    Args:
        env_options: the env kwargs of the run.
        chunk_size / execute: chunk execution.
        extra: anything else the results depend on (e.g. the policy's checkpoint).

    Examples:
        >>> run_setup({"image_size": 64, "max_steps": "standard"}, chunk_size=16, execute=12)
        {'chunk_size': 16, 'env_options': {'image_size': 64, 'max_steps': 'standard'}, 'execute': 12}
    """
    options = {k: v for k, v in (env_options or {}).items() if k not in MACHINE_LOCAL_OPTIONS}
    setup = {"env_options": _canonical(options), "chunk_size": chunk_size, "execute": execute}
    for key, value in (extra or {}).items():
        setup[str(key)] = _canonical(value)
    return json.loads(json.dumps(setup, sort_keys=True))


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: value}


def setup_changes(old: Mapping[str, Any] | None, new: Mapping[str, Any]) -> list[str]:
    """``["field: old -> new", ...]`` between two setups (``old=None``: recorded without one).

    Examples:
        >>> setup_changes(run_setup({"image_size": 224}), run_setup({"image_size": 64}))
        ['env_options.image_size: 224 -> 64']
    """
    if old is None:
        return ["(recorded without a setup, by an older nowwam)"]
    before, after = _flatten(dict(old)), _flatten(dict(new))
    missing = object()
    changes = []
    for key in sorted(set(before) | set(after)):
        a, b = before.get(key, missing), after.get(key, missing)
        if a != b:
            changes.append(f"{key}: {'(unset)' if a is missing else json.dumps(a)} -> {'(unset)' if b is missing else json.dumps(b)}")
    return changes


def changed_episodes(records: Iterable[Mapping[str, Any]], keys: Iterable[str], setup: Mapping[str, Any]) -> dict[str, list[str]]:
    """``{key: changes}`` of the recorded episodes among ``keys`` whose setup differs from ``setup``."""
    wanted = set(keys)
    out = {}
    for record in records:
        if record.get("key") in wanted and record.get("setup") != setup:
            out[record["key"]] = setup_changes(record.get("setup"), setup)
    return out
