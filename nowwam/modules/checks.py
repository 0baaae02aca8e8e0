"""Data-dependent input checks that stay out of compiled graphs (see :mod:`nowwam.value_checks`).

They live in the floor-0 module :mod:`nowwam.value_checks`, so that code below
``modules`` (the data pipeline's :mod:`nowwam.camera_images`) shares the one
switch; this module keeps the names importable where the model code has them.

Examples:
    >>> import torch
    >>> with value_checks(False):
    ...     check_finite("Demo", "x", torch.tensor([float("nan")]))  # skipped
"""
from nowwam.value_checks import check_finite, value_checks, value_checks_enabled

__all__ = ["check_finite", "value_checks", "value_checks_enabled"]
