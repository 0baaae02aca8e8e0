"""Evaluation protocols as named choices: what a LIBERO episode looks like.

=========== ============ ================================================ ===================
protocol    settle steps step limit (spatial / object / goal / libero_10) render flags
=========== ============ ================================================ ===================
standard    10           220 / 280 / 300 / 520 (openpi, OpenVLA-OFT)      the training data's
authors     30           400 / 400 / 400 / 700 (NowWAM, Fast-WAM)         the training data's
=========== ============ ================================================ ===================

Render flags are not part of the protocol: they default to what the policy's
training frames were rendered with (recorded in the policy bundle), because
they change pixels. The authors rendered their data with MuJoCo's default
flags (reflections on), so for them both coincide.
"""
from __future__ import annotations

from typing import Any

__all__ = ["EVAL_PROTOCOLS", "protocol_env_options", "TASK_STRINGS"]

#: ``eval.protocol`` values -> env options
EVAL_PROTOCOLS: dict[str, dict[str, Any]] = {
    "standard": {"settle_steps": 10, "max_steps": "standard"},
    "authors": {"settle_steps": 30, "max_steps": "authors"},
}

#: ``eval.liberoplus_task_string`` values
TASK_STRINGS = ("stripped", "verbatim")


def protocol_env_options(
    protocol: str,
    *,
    render_reflections: bool = True,
    max_steps: str | int | None = None,
    settle_steps: int | None = None,
) -> dict[str, Any]:
    """Env options of a named protocol; explicit ``max_steps`` / ``settle_steps`` override it.

    Examples:
        >>> o = protocol_env_options("authors")
        >>> o["settle_steps"], o["max_steps"], o["render"].is_default()
        (30, 'authors', True)
        >>> protocol_env_options("standard", render_reflections=False, max_steps=50)["max_steps"]
        50
    """
    from nowwam.envs.sim_hooks import RenderOptions

    if protocol not in EVAL_PROTOCOLS:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; expected one of {sorted(EVAL_PROTOCOLS)}.")
    out = dict(EVAL_PROTOCOLS[protocol])
    if max_steps is not None:
        out["max_steps"] = max_steps
    if settle_steps is not None:
        out["settle_steps"] = settle_steps
    out["render"] = RenderOptions(reflections=render_reflections)
    return out
