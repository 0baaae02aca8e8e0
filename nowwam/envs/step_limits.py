"""Per-suite episode step limits by name: what ``max_steps="standard"`` / ``"long"`` means.

Shared by the LIBERO, LIBERO-Plus and RoboCasa env makers (RoboCasa: 720
steps under either name) and read by the CLIs' ``--max-steps``.
"""
from __future__ import annotations

from nowwam.renamed import renamed_value

__all__ = ["RENAMED_STEP_LIMITS", "STEP_LIMITS", "STEP_LIMIT_NAMES", "step_limit"]

#: Per-suite episode step limits (policy steps, settle steps excluded).
#: ``"standard"``: openpi / OpenVLA-OFT; ``"long"``: the longer limits NowWAM, Fast-WAM and ImageWAM report with.
STEP_LIMITS: dict[str, dict[str, int]] = {
    "standard": {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
    "long": {"libero_spatial": 400, "libero_object": 400, "libero_goal": 400, "libero_10": 700, "libero_90": 400},
}

#: The named step limits (``max_steps=`` of the env makers, ``--max-steps`` of the CLIs).
STEP_LIMIT_NAMES = tuple(STEP_LIMITS)
#: Old names of :data:`STEP_LIMITS` entries, still accepted (with a warning).
RENAMED_STEP_LIMITS = {"authors": "long"}


def step_limit(suite: str, protocol: str | int = "standard") -> int:
    """Episode step limit of ``suite`` under ``protocol``.

    Args:
        suite: LIBERO suite name.
        protocol: a name of :data:`STEP_LIMITS` (``"standard"``, ``"long"``;
            the old ``"authors"`` means ``"long"``) or an explicit int.

    Examples:
        >>> step_limit("libero_10"), step_limit("libero_10", "long"), step_limit("libero_goal", 50)
        (520, 700, 50)
    """
    protocol = renamed_value(protocol, RENAMED_STEP_LIMITS, "max_steps")
    if isinstance(protocol, int):
        if protocol < 1:
            raise ValueError(f"step limit must be >= 1, got {protocol}")
        return protocol
    if protocol not in STEP_LIMITS:
        raise ValueError(f"unknown step-limit protocol {protocol!r}; use one of {sorted(STEP_LIMITS)} or an int")
    if suite not in STEP_LIMITS[protocol]:
        raise ValueError(f"unknown LIBERO suite {suite!r}; known: {sorted(STEP_LIMITS[protocol])}")
    return STEP_LIMITS[protocol][suite]
