"""Which policy and which run a record belongs to: a digest of the weights, a run id.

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

import hashlib
import json
from collections.abc import Mapping
from typing import Any

import torch

__all__ = ["run_id", "weights_digest"]


def weights_digest(policy: Any) -> str | None:
    """SHA-256 of a module's class and its ``state_dict()`` (names, dtypes, shapes, bytes); None without one.

    Equal for two copies of the same weights whatever their device, different
    as soon as one value differs. Buffers count (a normaliser's statistics, a
    constant policy's action).

    Examples:
        >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
        >>> _ = b.load_state_dict(a.state_dict())
        >>> weights_digest(a) == weights_digest(b), len(weights_digest(a))
        (True, 64)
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
            tensor = value.detach().to("cpu").contiguous().reshape(-1)
            digest.update(f"{name}:{tensor.dtype}:{tuple(value.shape)}\n".encode())
            digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
        else:  # extra state of a module: its representation
            digest.update(f"{name}:{value!r}\n".encode())
    return digest.hexdigest()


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
