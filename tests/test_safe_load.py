"""nowwam.safe_load: numeric numpy arrays load, object arrays and oversized declarations do not (issue 21.7)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from nowwam.safe_load import NUMPY_ARRAY_GLOBALS, UnsafeArrayError, load_with_numpy_arrays

_reconstruct = np.core.multiarray._reconstruct


class _ObjectDtype:
    """Pickles as ``numpy.dtype("O8")`` called without the BUILD step that torch's unpickler refuses."""

    def __reduce__(self):
        return (np.dtype, ("O8", False, True))


class _ObjectArray:
    """Pickles as an ndarray rebuilt with an object dtype and a list of Python values as its data."""

    def __init__(self, values):
        self.values = list(values)

    def __reduce__(self):
        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, (len(self.values),), _ObjectDtype(), False, self.values))


class _Declared:
    """Pickles as ``_reconstruct(ndarray, shape, dtype)`` with no data: numpy allocates the declared shape."""

    def __init__(self, shape, dtype=b"b"):
        self.shape, self.dtype = shape, dtype

    def __reduce__(self):
        return (_reconstruct, (np.ndarray, self.shape, self.dtype))


def test_numeric_arrays_still_load(tmp_path):
    path = tmp_path / "ok.pt"
    state = {"rng": np.arange(624, dtype=np.uint32), "pos": np.arange(3.0), "names": np.array(["ab", "c"]),
             "t": torch.ones(2)}
    torch.save(state, path)
    back = load_with_numpy_arrays(path)
    assert np.array_equal(back["rng"], state["rng"]) and back["names"].tolist() == ["ab", "c"]
    assert back["pos"].tolist() == [0.0, 1.0, 2.0] and torch.equal(back["t"], state["t"])


def test_an_object_array_is_refused(tmp_path):
    path = tmp_path / "objects.pt"
    torch.save({"x": _ObjectArray([1, "a", None])}, path)
    with pytest.raises(UnsafeArrayError, match="object") as err:
        load_with_numpy_arrays(path)
    assert str(path) in str(err.value)


def test_an_array_declaring_more_bytes_than_the_file_holds_is_refused_before_allocating(tmp_path):
    path = tmp_path / "huge.pt"
    torch.save(_Declared((1 << 33,)), path)  # 8 GiB declared in a file of a few hundred bytes
    with pytest.raises(UnsafeArrayError, match="declares") as err:
        load_with_numpy_arrays(path)
    assert str(path) in str(err.value)


def test_declarations_add_up_against_the_file_size(tmp_path):
    """Many small arrays without data must not add up to more than the file could hold."""
    path = tmp_path / "many.pt"
    torch.save([_Declared((4096,)) for _ in range(64)], path)
    with pytest.raises(UnsafeArrayError, match="declares"):
        load_with_numpy_arrays(path)


def test_the_allow_list_names_no_object_or_void_dtype():
    plain = [g for g in NUMPY_ARRAY_GLOBALS if not isinstance(g, tuple)]
    assert np.dtypes.ObjectDType not in plain and np.dtypes.VoidDType not in plain
