"""Data-dependent input checks that stay out of compiled graphs.

Checks on *values* (``torch.isfinite(x).all()``, ``text_mask[:, 0].all()``)
read a tensor back to Python: inside :func:`torch.compile` each one is a
graph break, and on a GPU each one is a device-to-host sync. Checks on
*shapes and dtypes* are free (they become guards of the compiled graph) and
always run.

So value checks run in eager code and are skipped while Dynamo traces
(:func:`torch.compiler.is_compiling`); the compiled entry points run them
once per call *outside* the graph instead (e.g.
:meth:`nowwam.modules.NowWAMActor.compile`), where the action chunk has to
come back to the host anyway. :func:`value_checks` turns them off entirely
(e.g. for benchmarking eager code).

A floor-0 module (it imports only torch), so that the pixel helpers of
:mod:`nowwam.camera_images`, which the data pipeline uses too, share the one
switch; :mod:`nowwam.modules.checks` re-exports it.

Examples:
    >>> import torch
    >>> check_finite("Demo", "x", torch.tensor([1.0, float("nan")]))
    Traceback (most recent call last):
    ...
    ValueError: Demo: x contains NaN or inf values.
    >>> with value_checks(False):
    ...     check_finite("Demo", "x", torch.tensor([float("nan")]))  # skipped
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["check_finite", "value_checks", "value_checks_enabled"]

_ENABLED = True


def value_checks_enabled() -> bool:
    """Whether data-dependent checks run here (never while Dynamo traces)."""
    return _ENABLED and not torch.compiler.is_compiling()


@contextlib.contextmanager
def value_checks(enabled: bool) -> Iterator[None]:
    """Turn data-dependent input checks on or off inside the block."""
    global _ENABLED
    previous, _ENABLED = _ENABLED, bool(enabled)
    try:
        yield
    finally:
        _ENABLED = previous


def check_finite(who: str, name: str, tensor: torch.Tensor | None) -> None:
    """Raise ``ValueError`` naming ``who`` / ``name`` if ``tensor`` has NaN or inf (when checks are on)."""
    if tensor is None or not value_checks_enabled() or not torch.is_floating_point(tensor):
        return
    if tensor.numel() and not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{who}: {name} contains NaN or inf values.")
