"""Pickle-free loading of ``torch.save`` files that hold numpy arrays.

``torch.load(weights_only=True)`` refuses numpy arrays unless the globals that
rebuild one are allowed; :data:`NUMPY_ARRAY_GLOBALS` allows exactly those,
nothing else, so a crafted file still cannot run code. Two of them are
replaced by checked versions, registered under the names numpy's pickles use:

* ``numpy.dtype`` refuses object and void dtypes (an object array's "data" is
  a list of Python objects, and a void dtype can hide one), whichever way the
  pickle builds them;
* ``numpy.core.multiarray._reconstruct`` (and numpy 2's ``numpy._core`` name)
  refuses an array whose declared size exceeds what the file can hold:
  an honest array's bytes are in the file, so the sum of the declared sizes
  is bounded by the file's size (:data:`MAX_ARRAY_BYTES` when no file size is
  known, e.g. when :data:`NUMPY_ARRAY_GLOBALS` is used directly). numpy
  allocates the declared shape before any data arrives, so this check must
  come first.

:func:`load_with_numpy_arrays` also walks what it loaded and refuses any
object array left.
"""
from __future__ import annotations

import contextvars
import io
import math
import os
from typing import Any

import numpy as np
import torch

__all__ = ["load_with_numpy_arrays", "read_json_bounded", "NUMPY_ARRAY_GLOBALS", "MAX_ARRAY_BYTES", "UnsafeArrayError"]

#: Bytes one array may declare when the size of the file being read is not known.
MAX_ARRAY_BYTES = 1 << 32

_reconstruct = np.core.multiarray._reconstruct


class UnsafeArrayError(ValueError):
    """A pickled numpy array nowwam refuses: an object / void dtype, or a size the file cannot hold."""


class _Budget:
    """Bytes the arrays of one file may still declare (``None``: only the per-array cap applies)."""

    def __init__(self, total: int | None, where: str) -> None:
        self.left, self.where = total, where


_budget: contextvars.ContextVar[_Budget | None] = contextvars.ContextVar("nowwam_safe_load_budget", default=None)


def _where() -> str:
    budget = _budget.get()
    return f"{budget.where}: " if budget is not None else ""


def _check_dtype(dtype: np.dtype, where: str | None = None) -> np.dtype:
    if dtype.hasobject or dtype.kind in "OV":
        prefix = f"{where}: " if where is not None else _where()
        raise UnsafeArrayError(f"{prefix}refusing a numpy array of dtype {dtype!r}: object and void arrays hold "
                               "Python objects, which nowwam never loads from a file")
    return dtype


def _checked_dtype(*args: Any) -> np.dtype:
    """``numpy.dtype(*args)``, refusing object and void dtypes."""
    return _check_dtype(np.dtype(*args))


def _checked_reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """numpy's array rebuilder, after checking the type, the dtype and the declared size."""
    if subtype is not np.ndarray:
        raise UnsafeArrayError(f"{_where()}refusing to rebuild a {subtype!r}: only plain numpy arrays are loaded")
    dtype = _check_dtype(np.dtype(dtype))
    dims = tuple(shape) if isinstance(shape, (tuple, list)) else (shape,)
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims):
        raise UnsafeArrayError(f"{_where()}refusing a numpy array of shape {shape!r}")
    nbytes = math.prod(dims) * dtype.itemsize
    budget = _budget.get()
    limit = MAX_ARRAY_BYTES if budget is None or budget.left is None else budget.left
    if nbytes > limit:
        raise UnsafeArrayError(f"{_where()}a numpy array declares shape {dims} of {dtype} ({nbytes} bytes), more "
                               f"than the file can hold ({limit} bytes left); refusing to allocate it")
    if budget is not None and budget.left is not None:
        budget.left -= nbytes
    return _reconstruct(subtype, shape, dtype)


#: What rebuilding a numeric ``np.ndarray`` from a pickle needs (and nothing more): the checked
#: array rebuilder and dtype constructor under numpy's names, the array class and the numeric
#: dtype classes (no object or void dtypes). For ``torch.serialization.safe_globals``.
NUMPY_ARRAY_GLOBALS: list[Any] = [
    (_checked_reconstruct, "numpy.core.multiarray._reconstruct"),
    (_checked_reconstruct, "numpy._core.multiarray._reconstruct"),
    (_checked_dtype, "numpy.dtype"),
    np.ndarray,
] + [
    getattr(np.dtypes, name) for name in dir(getattr(np, "dtypes", None)) if name.endswith("DType")
    and name not in ("ObjectDType", "VoidDType")
]


def _refuse_object_arrays(obj: Any, where: str, depth: int = 0) -> None:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, where)
    elif depth < 64 and isinstance(obj, dict):
        for value in obj.values():
            _refuse_object_arrays(value, where, depth + 1)
    elif depth < 64 and isinstance(obj, (list, tuple)):
        for value in obj:
            _refuse_object_arrays(value, where, depth + 1)


def load_with_numpy_arrays(path: str | os.PathLike | io.BytesIO, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``, numeric numpy arrays allowed.

    Raises:
        UnsafeArrayError: an object or void array, or arrays declaring more bytes than the file
            holds (the message names the file).
        pickle.UnpicklingError: anything else outside the allow-list (torch's own refusal).

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "states.pt")
        >>> torch.save(np.arange(6.0).reshape(2, 3), path)
        >>> load_with_numpy_arrays(path).shape
        (2, 3)
    """
    if isinstance(path, io.BytesIO):
        size, where = len(path.getbuffer()), "the buffer"
    else:
        size, where = os.path.getsize(path), str(path)
    token = _budget.set(_Budget(size, where))
    try:
        with torch.serialization.safe_globals(NUMPY_ARRAY_GLOBALS):
            loaded = torch.load(path, map_location=map_location, weights_only=True)
        _refuse_object_arrays(loaded, where)
    except UnsafeArrayError:
        raise
    except Exception as err:
        cause = err.__cause__ or err.__context__
        if isinstance(cause, UnsafeArrayError):  # torch wraps what our rebuilders raise
            raise cause from None
        raise
    finally:
        _budget.reset(token)
    return loaded


def read_json_bounded(path: str | os.PathLike, max_bytes: int, what: str = "the file") -> Any:
    """The JSON content of ``path``, its size checked before it is read and the read itself capped.

    For JSON a user may have been sent (a policy folder's ``normalizer.json``, an authors'
    checkpoint's ``config.json``): ``stat`` first, so a huge file is refused before any of it is
    read, then at most ``max_bytes + 1`` bytes, so a file that grows in between is refused too.

    Raises:
        ValueError: larger than ``max_bytes`` (the message says ``what`` may hold no more),
            unreadable, or not UTF-8 JSON; each names ``path``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "x.json"
        >>> _ = path.write_text('{"a": 1}')
        >>> read_json_bounded(path, 64)
        {'a': 1}
        >>> read_json_bounded(path, 4, "a tiny file")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: .../x.json is 8 bytes, more than the 4 a tiny file may hold
    """
    import json

    try:
        size = os.stat(path).st_size
        if size > max_bytes:
            raise ValueError(f"{path} is {size} bytes, more than the {max_bytes} {what} may hold")
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
        if len(raw) > max_bytes:
            raise ValueError(f"{path} grew past the {max_bytes} bytes {what} may hold while being read")
        return json.loads(raw.decode("utf-8"))
    except OSError as err:
        raise ValueError(f"{path} cannot be read: {err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not JSON: {err}") from None
