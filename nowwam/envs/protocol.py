"""Evaluation protocols as named choices: what a LIBERO episode looks like.

Defined here, with the envs they configure, so that the training config (which validates
``eval.protocol``) and the harness read one table. ``nowwam.eval.protocol`` re-exports it.

=========== ============ ================================================ ===================
protocol    settle steps step limit (spatial / object / goal / libero_10) render flags
=========== ============ ================================================ ===================
standard    10           220 / 280 / 300 / 520 (openpi, OpenVLA-OFT)      the training data's
long        30           400 / 400 / 400 / 700 (NowWAM, Fast-WAM)         the training data's
=========== ============ ================================================ ===================

Render flags are not part of the protocol: they default to what the policy's
training frames were rendered with (recorded in the policy bundle), because
they change pixels. NowWAM's data was rendered with MuJoCo's default
flags (reflections on), so for it both coincide. ``"authors"`` is the old name
of ``"long"`` (still accepted, with a warning).
"""
from __future__ import annotations

from typing import Any

from nowwam.envs.liberoplus import TASK_STRINGS
from nowwam.renamed import renamed_value

__all__ = ["EVAL_PROTOCOLS", "RENAMED_PROTOCOLS", "protocol_env_options", "TASK_STRINGS"]

#: ``eval.protocol`` values -> env options
EVAL_PROTOCOLS: dict[str, dict[str, Any]] = {
    "standard": {"settle_steps": 10, "max_steps": "standard"},
    "long": {"settle_steps": 30, "max_steps": "long"},
}
#: Old ``eval.protocol`` names, still accepted (with a warning)
RENAMED_PROTOCOLS: dict[str, str] = {"authors": "long"}



def protocol_env_options(
    protocol: str,
    *,
    render_reflections: bool = True,
    max_steps: str | int | None = None,
    settle_steps: int | None = None,
) -> dict[str, Any]:
    """Env options of a named protocol; explicit ``max_steps`` / ``settle_steps`` override it.

    Examples:
        >>> o = protocol_env_options("long")
        >>> o["settle_steps"], o["max_steps"], o["render"].is_default()
        (30, 'long', True)
        >>> protocol_env_options("standard", render_reflections=False, max_steps=50)["max_steps"]
        50
    """
    from nowwam.envs.sim_hooks import RenderOptions

    protocol = renamed_value(protocol, RENAMED_PROTOCOLS, "eval.protocol")
    if protocol not in EVAL_PROTOCOLS:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; expected one of {sorted(EVAL_PROTOCOLS)}.")
    out = dict(EVAL_PROTOCOLS[protocol])
    if max_steps is not None:
        out["max_steps"] = max_steps
    if settle_steps is not None:
        out["settle_steps"] = settle_steps
    out["render"] = RenderOptions(reflections=render_reflections)
    return out
