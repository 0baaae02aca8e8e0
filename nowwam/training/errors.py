"""The trainer's own errors, apart so that the loop and the parallel strategies both raise them."""
from __future__ import annotations

__all__ = ["NONFINITE_POLICIES", "NonFiniteError", "ResumeConfigError"]

#: ``train.nonfinite`` values: on a NaN/inf loss or gradient norm, raise :class:`NonFiniteError` or skip the update
NONFINITE_POLICIES = ("stop", "skip")


class NonFiniteError(FloatingPointError):
    """A NaN/inf loss or gradient norm (``train.nonfinite="stop"``) or a checkpoint that would hold one."""


class ResumeConfigError(ValueError):
    """The run folder's checkpoint was trained with a config that differs in a fatal field."""
