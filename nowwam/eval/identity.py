"""Which policy and which run a record belongs to: a digest of the policy (weights and settings), a run id.

A setup string (``--policy pkg:factory``, a checkpoint's relative path) does not
say which weights ran: two trainings leave ``checkpoints/step_00001000.pt`` at
the same relative path, and their shards merged into one table. Every record
therefore carries, in its setup, :func:`weights_digest` of the policy that ran
it, and every record and shard manifest the :func:`run_id` of its evaluation
(the task list and the whole setup, digest included), so resuming with other
weights is refused like any changed setup, and :func:`~nowwam.eval.merge_shards`
refuses shards of different policies or runs.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from typing import Any

import torch

__all__ = ["run_id", "weights_digest", "plain_settings"]


def weights_digest(policy: Any) -> str | None:
    """SHA-256 of everything a module's actions depend on; None for an object without ``state_dict``.

    Hashed: the class, its ``state_dict()`` (names, dtypes, shapes, bytes:
    weights and buffers, a normaliser's statistics included) and the plain
    settings of every submodule (:func:`plain_settings`: a normaliser's clamp
    and rule, an actor's precision, a gripper convention, a policy folder's
    config, encoders and recipe, a random policy's scale). Two policies with
    the same weights but another setting act differently, so they get
    different digests and their shards are not merged as one run.

    Equal for two copies of the same policy whatever their device or the
    folder they were loaded from (paths a library records, ``name_or_path``,
    are not settings); different as soon as one value or setting differs.

    Examples:
        >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
        >>> _ = b.load_state_dict(a.state_dict())
        >>> weights_digest(a) == weights_digest(b), len(weights_digest(a))
        (True, 64)
        >>> b.scale = 0.5  # a plain attribute the forward might read
        >>> weights_digest(a) == weights_digest(b)
        False
        >>> del b.scale
        >>> with torch.no_grad():
        ...     b.bias[0] += 1
        >>> weights_digest(a) == weights_digest(b)
        False
        >>> weights_digest(len) is None
        True
    """
    state_dict = getattr(policy, "state_dict", None)
    if not callable(state_dict):
        return None
    digest = hashlib.sha256(f"{type(policy).__module__}.{type(policy).__qualname__}\n".encode())
    for name, value in sorted(state_dict().items()):
        if isinstance(value, torch.Tensor):
            _update_tensor(digest, name, value)
        else:  # extra state of a module: its representation
            digest.update(f"{name}:{value!r}\n".encode())
    digest.update(json.dumps(plain_settings(policy), sort_keys=True).encode())
    return digest.hexdigest()


def plain_settings(policy: Any) -> dict[str, Any]:
    """``{module name: {attribute: value}}``: the plain (non-tensor, non-module) public attributes of each submodule.

    Values are kept when they are JSON-like (numbers, strings, None, lists,
    tuples, dicts of those), dataclasses (as dicts) or dtypes; a tensor held as
    a plain attribute counts by its SHA-256. Anything else (a generator, a
    tokenizer, a config object) counts by its type only: its ``repr`` may hold
    a memory address, which would differ between two copies. Left out:
    ``training`` (train / eval mode is set by the harness), the attributes
    naming where a part was loaded from (``name_or_path``) and those a class
    lists in ``identity_skip`` (a policy folder's model card).

    Examples:
        >>> m = torch.nn.Sequential(torch.nn.Dropout(0.25))
        >>> plain_settings(m)["0"]
        {'inplace': False, 'p': 0.25}
    """
    named = getattr(policy, "named_modules", None)
    modules = list(named()) if callable(named) else [("", policy)]
    out: dict[str, Any] = {}
    for name, module in modules:
        skip = {*_NOT_SETTINGS, *getattr(type(module), "identity_skip", ())}
        settings = {key: _plain(value) for key, value in sorted(vars(module).items())
                    if not key.startswith("_") and key not in skip}
        if settings:
            out[name] = settings
    return out


#: public attributes that are not settings of what a policy does
_NOT_SETTINGS = ("training", "name_or_path")


def _update_tensor(digest: Any, name: str, value: torch.Tensor) -> None:
    tensor = value.detach().to("cpu").contiguous().reshape(-1)
    digest.update(f"{name}:{tensor.dtype}:{tuple(value.shape)}\n".encode())
    digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")


def _plain(value: Any, depth: int = 0) -> Any:
    """``value`` as JSON for the digest (see :func:`plain_settings`)."""
    if depth > 16:  # a self-referencing structure: its type is enough
        return f"<{type(value).__qualname__}>"
    if value is None or isinstance(value, (bool, int, float, str)):
        return value  # json.dumps writes a float exactly (repr), NaN and inf included
    if type(value).__module__ == "numpy" and getattr(value, "shape", None) == ():
        return _plain(value.item(), depth + 1)  # a numpy scalar, as its Python value
    if isinstance(value, (list, tuple)):
        return [_plain(v, depth + 1) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v, depth + 1) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"dataclass": type(value).__qualname__, **_plain(dataclasses.asdict(value), depth + 1)}
    if isinstance(value, torch.dtype):
        return str(value)
    if isinstance(value, torch.Tensor):
        tensor_digest = hashlib.sha256()
        _update_tensor(tensor_digest, "", value)
        return {"tensor": tensor_digest.hexdigest()}
    return f"<{type(value).__module__}.{type(value).__qualname__}>"


def run_id(protocol: str, setup: Mapping[str, Any]) -> str:
    """16 hex digits naming one evaluation: its whole task list (a protocol digest) and its setup.

    Every shard of one sharded run computes the same id; a changed task list,
    env option or policy gives another.

    Examples:
        >>> run_id("abc", {"policy_digest": "1"}) == run_id("abc", {"policy_digest": "1"})
        True
        >>> run_id("abc", {"policy_digest": "1"}) == run_id("abc", {"policy_digest": "2"})
        False
    """
    payload = json.dumps({"protocol": protocol, "setup": setup}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]
