"""Pickle-free loading of ``torch.save`` files that hold numpy arrays.

``torch.load(weights_only=True)`` refuses numpy arrays unless the three globals
that rebuild one are allowed; this allows exactly those, nothing else, so a
crafted file still cannot run code.
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

__all__ = ["load_with_numpy_arrays", "NUMPY_ARRAY_GLOBALS"]

#: What rebuilding a numeric ``np.ndarray`` from a pickle needs (and nothing more): the
#: array rebuilder, the array and dtype classes and the numeric dtype classes (no object arrays).
NUMPY_ARRAY_GLOBALS = [np.core.multiarray._reconstruct, np.ndarray, np.dtype] + [
    getattr(np.dtypes, name) for name in dir(getattr(np, "dtypes", None)) if name.endswith("DType")
    and name not in ("ObjectDType", "VoidDType")
]


def load_with_numpy_arrays(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``, numpy arrays allowed.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "states.pt")
        >>> torch.save(np.arange(6.0).reshape(2, 3), path)
        >>> load_with_numpy_arrays(path).shape
        (2, 3)
    """
    with torch.serialization.safe_globals(NUMPY_ARRAY_GLOBALS):
        return torch.load(path, map_location=map_location, weights_only=True)
