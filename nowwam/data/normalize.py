"""Per-dimension bounds to ``[-1, 1]`` (min/max or mean -+ std) that travel with the checkpoint.

The authors normalise actions and proprio state per dimension with the
dataset's min/max; the z-score rule uses the same affine map with the bounds
``mean -+ std``, hence the name :class:`BoundsNormalize` (``MinMaxNormalize``
is its former name, kept as an alias). Evaluation must un-normalise with
*exactly* the training statistics, so the normaliser keeps them in its
``state_dict`` (as module "extra state", together with the keys): a bare
``BoundsNormalize()`` restored with ``load_state_dict`` is the same
normaliser, without access to the dataset. A stored state (a checkpoint's,
a policy folder's ``normalizer.json``) goes through the same checks as fresh
statistics (:meth:`BoundsNormalize.set_extra_state`).

A dimension with ``max == min`` (e.g. a gripper that never moves in a small
dataset, or a padded action dim) maps to ``0`` and un-normalises back to
``min``: no division by zero. NowWAM's rules are an option
(:data:`NORMALIZER_RULES` ``"minmax_clamped"``, formerly ``"authors"``): normalised
values clamped to ``[-5, 5]`` and a dimension with range ``< 1e-4`` mapped to ``x - min``.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.keys import ACTION_CHUNK_KEY, ACTION_KEY, STATE_KEY
from nowwam.safe_load import read_json_bounded

__all__ = ["BoundsNormalize", "MinMaxNormalize", "compute_min_max", "NORMALIZER_RULES", "NORMALIZER_STATISTIC",
           "RENAMED_NORMALIZERS", "NORMALIZER_JSON_MAX_BYTES", "read_normalizer_json"]

#: ``data.normalizer`` values -> :class:`BoundsNormalize` options
NORMALIZER_RULES: dict[str, dict[str, Any]] = {
    "minmax": {"clamp": None, "constant": "zero", "eps": 1e-8},
    "minmax_clamped": {"clamp": 5.0, "constant": "offset", "eps": 1e-4},
    # (x - mean) / std through the same transform (see from_dataset(statistic="zscore")); a std-0 dim -> 0
    "zscore": {"clamp": None, "constant": "zero", "eps": 1e-8},
    # the authors' RoboCasa rule (github xmz111/NowWAM, training/robocasa_data.py): z-score, then clip to [-5, 5]
    "zscore_clamped": {"clamp": 5.0, "constant": "zero", "eps": 1e-8},
}
#: ``data.normalizer`` values -> the statistic :meth:`BoundsNormalize.from_dataset` reads
NORMALIZER_STATISTIC: dict[str, str] = {"minmax": "minmax", "minmax_clamped": "minmax", "zscore": "zscore",
                                          "zscore_clamped": "zscore"}
#: Old ``data.normalizer`` names, still accepted (with a warning) where a config is read
RENAMED_NORMALIZERS: dict[str, str] = {"authors": "minmax_clamped"}
#: largest ``normalizer.json`` read: the biggest state and action sizes a model may have (MODEL_BOUNDS) take a few
#: MB as indented JSON; a file read whole must not be allowed to ask for more
NORMALIZER_JSON_MAX_BYTES = 16 << 20


def read_normalizer_json(path: str | os.PathLike, *, max_bytes: int = NORMALIZER_JSON_MAX_BYTES) -> Any:
    """The content of a stored ``normalizer.json`` (for :meth:`BoundsNormalize.from_json`), its size checked first.

    The size is read with ``stat`` before the file is: a shared policy folder
    cannot make the loader read hundreds of megabytes.

    Raises:
        ValueError: the file is larger than ``max_bytes``, unreadable, or not
            UTF-8 JSON (each naming ``path``).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "normalizer.json"
        >>> _ = path.write_text("null")
        >>> read_normalizer_json(path) is None
        True
        >>> read_normalizer_json(path, max_bytes=2)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: .../normalizer.json is 4 bytes, more than the 2 a normalizer.json may hold
    """
    return read_json_bounded(path, max_bytes, "a normalizer.json")


def _count(value: Any) -> Any:
    return len(value) if isinstance(value, (list, tuple)) else repr(value)


def _numbers(value: Any, name: str, where: str) -> torch.Tensor:
    """A JSON list of numbers as a float tensor; anything else (strings, dicts) is refused by name."""
    def flat(v):
        return [x for item in v for x in flat(item)] if isinstance(v, (list, tuple)) else [v]

    if not isinstance(value, (list, tuple)) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat(value)):
        raise ValueError(f"the stored {name} must be lists of numbers, got {str(value)[:80]}")
    return torch.tensor(value, dtype=torch.float32)


def _key_str(key: NestedKey) -> str:
    return key if isinstance(key, str) else ".".join(key)


def _as_key(key: NestedKey) -> NestedKey:
    return key if isinstance(key, str) else tuple(key)


def compute_min_max(td: TensorDictBase, keys: Sequence[NestedKey]) -> dict[NestedKey, tuple[torch.Tensor, torch.Tensor]]:
    """Per-dimension min and max of ``keys`` over all leading dims of ``td``.

    Args:
        td: data holding the keys (e.g. a dataset's memmapped frames after a
            :class:`~nowwam.data.chunking.DeltaActions` pass).
        keys: keys to reduce. The last dim is kept, every other dim reduced.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.tensor([[0.0, 1.0], [2.0, 1.0]])}, [2])
        >>> lo, hi = compute_min_max(td, ["action"])["action"]
        >>> lo.tolist(), hi.tolist()
        ([0.0, 1.0], [2.0, 1.0])
    """
    out = {}
    for key in keys:
        x = td.get(key, None)
        if x is None:
            raise KeyError(f"compute_min_max: key {key!r} not found; available: {sorted(map(str, td.keys(True, True)))}.")
        x = x.reshape(-1, x.shape[-1]).float()
        out[_as_key(key)] = (x.min(0).values, x.max(0).values)
    return out


class BoundsNormalize(Transform):
    """Map each key's values from per-dimension bounds ``[low, high]`` to ``[-1, 1]``.

    The bounds are the data's min/max (:data:`NORMALIZER_RULES` ``"minmax"``,
    ``"authors"``) or ``mean -+ std`` (``"zscore"``, see :meth:`from_dataset`).

    ``forward`` normalises (data side: replay-buffer batches), ``inv``
    un-normalises (policy side: the predicted chunk back to env actions), and
    :meth:`normalize` / :meth:`unnormalize` do the same on bare tensors.

    Args:
        stats: ``{key: (min, max)}`` with 1-D tensors of the key's last dim.
            May be empty when the normaliser will be restored with
            ``load_state_dict``.
        clip: clamp normalised values to ``[-1, 1]`` (for data outside the
            training range at evaluation).
        eps: ranges ``max - min <= eps`` count as constant (``< eps`` with
            ``constant="offset"``).
        clamp: clamp normalised values to ``[-clamp, clamp]`` (authors: 5).
        constant: a constant dim maps to ``0`` (``"zero"``) or to ``x - min``
            (``"offset"``, the authors').

    Examples:
        >>> from tensordict import TensorDict
        >>> norm = BoundsNormalize({"action": (torch.tensor([0.0, 5.0]), torch.tensor([2.0, 5.0]))})
        >>> td = norm(TensorDict({"action": torch.tensor([[1.0, 5.0]])}, [1]))
        >>> td["action"].tolist()                 # constant dim -> 0
        [[0.0, 0.0]]
        >>> norm.inv(td)["action"].tolist()
        [[1.0, 5.0]]

        Restore from a checkpoint without the dataset:

        >>> fresh = BoundsNormalize()
        >>> _ = fresh.load_state_dict(norm.state_dict())
        >>> fresh.unnormalize("action", torch.tensor([-1.0, 1.0])).tolist()
        [0.0, 5.0]

        NowWAM's rules: clamp to [-5, 5], a constant dim keeps ``x - min``:

        >>> auth = BoundsNormalize({"a": (torch.tensor([0.0, 5.0]), torch.tensor([2.0, 5.0]))},
        ...                        **NORMALIZER_RULES["minmax_clamped"])
        >>> auth.normalize("a", torch.tensor([100.0, 5.5])).tolist()
        [5.0, 0.5]
        >>> auth.unnormalize("a", torch.tensor([0.0, 0.5])).tolist()
        [1.0, 5.5]
    """

    def __init__(
        self,
        stats: Mapping[NestedKey, tuple[torch.Tensor, torch.Tensor]] | None = None,
        *,
        clip: bool = False,
        eps: float = 1e-8,
        clamp: float | None = None,
        constant: str = "zero",
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if constant not in ("zero", "offset"):
            raise ValueError(f"BoundsNormalize: constant must be 'zero' or 'offset', got {constant!r}.")
        if clamp is not None and not clamp > 0:
            raise ValueError(f"BoundsNormalize: clamp must be > 0 or None, got {clamp!r}.")
        self.clip = clip
        self.eps = float(eps)
        self.clamp = None if clamp is None else float(clamp)
        self.constant = constant
        self._set_stats(stats or {})

    # -- construction -----------------------------------------------------
    @classmethod
    def from_dataset(
        cls,
        dataset: Any,
        keys: Mapping[NestedKey, NestedKey] | None = None,
        *,
        statistic: str = "minmax",
        dims: Mapping[NestedKey, Sequence[int] | None] | None = None,
        **kwargs: Any,
    ) -> "BoundsNormalize":
        """Build from a :class:`~nowwam.data.FrameDataset`'s recorded statistics.

        Args:
            dataset: a :class:`~nowwam.data.FrameDataset` (its ``stats``).
            keys: ``{key to normalise: key whose statistics to use}``.
                Defaults to the action chunk and the single action using the
                action statistics, and the state using its own.
            statistic: ``"minmax"`` (to [-1, 1] by min/max) or ``"zscore"``
                (``(x - mean) / std``: the bounds become ``mean -+ std``, so
                the same transform, checkpoint state and export apply).
            dims: ``{key: indices}`` to normalise only those dims of a key
                (the others pass unchanged: bounds ``-1, 1``); ``None`` or a
                missing key: all dims (the authors' RoboCasa state: 0, 1, 2, 9, 10, 11).
            **kwargs: :class:`BoundsNormalize` options (:data:`NORMALIZER_RULES`).
        """
        if statistic not in ("minmax", "zscore"):
            raise ValueError(f"BoundsNormalize.from_dataset: statistic must be 'minmax' or 'zscore', got {statistic!r}.")
        if keys is None:
            keys = {ACTION_CHUNK_KEY: ACTION_KEY, ACTION_KEY: ACTION_KEY, STATE_KEY: STATE_KEY}
        dims = {_as_key(k): v for k, v in (dims or {}).items()}
        stats = {}
        for key, source in keys.items():
            entry = dataset.stats.get(_key_str(source))
            if entry is None:
                raise KeyError(f"BoundsNormalize.from_dataset: no statistics for {source!r}; recorded: {sorted(dataset.stats)}.")
            if statistic == "zscore":
                mean, std = torch.tensor(entry["mean"]), torch.tensor(entry["std"])
                low, high = mean - std, mean + std
            else:
                low, high = torch.tensor(entry["min"]), torch.tensor(entry["max"])
            chosen = dims.get(_as_key(key))
            if chosen is not None:
                index = torch.as_tensor(list(chosen), dtype=torch.long)
                if index.numel() and (index.min() < 0 or index.max() >= low.numel()):
                    raise ValueError(f"BoundsNormalize.from_dataset: dims {list(chosen)} out of range for {source!r} "
                                     f"({low.numel()} dims).")
                keep = torch.zeros(low.numel(), dtype=torch.bool)
                keep[index] = True
                # untouched dims: bounds -1, 1 make 2 (x + 1) / 2 - 1 = x
                low, high = torch.where(keep, low, -torch.ones_like(low)), torch.where(keep, high, torch.ones_like(high))
            stats[key] = (low, high)
        return cls(stats, **kwargs)

    def _set_stats(self, stats: Mapping[NestedKey, tuple[torch.Tensor, torch.Tensor]]) -> None:
        for name in [n for n, _ in self.named_buffers(recurse=False) if n.startswith(("low_", "high_"))]:
            delattr(self, name)
        self.keys: list[NestedKey] = []
        for i, (key, (low, high)) in enumerate(stats.items()):
            low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
            high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
            if low.shape != high.shape:
                raise ValueError(f"BoundsNormalize: min and max of {key!r} have shapes {tuple(low.shape)} and {tuple(high.shape)}.")
            if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
                raise ValueError(f"BoundsNormalize: statistics of {key!r} contain NaN or inf.")
            if (high < low).any():
                raise ValueError(f"BoundsNormalize: max < min for {key!r} at dims {(high < low).nonzero().flatten().tolist()}.")
            # non-persistent: the values travel through get/set_extra_state so a
            # fresh, empty normaliser can load them.
            self.register_buffer(f"low_{i}", low, persistent=False)
            self.register_buffer(f"high_{i}", high, persistent=False)
            self.keys.append(_as_key(key))
        self.in_keys = list(self.keys)
        self.out_keys = list(self.keys)
        self.in_keys_inv = list(self.keys)
        self.out_keys_inv = list(self.keys)

    def get_extra_state(self) -> dict:
        return {
            "keys": [list(k) if isinstance(k, tuple) else k for k in self.keys],
            "low": [getattr(self, f"low_{i}").cpu() for i in range(len(self.keys))],
            "high": [getattr(self, f"high_{i}").cpu() for i in range(len(self.keys))],
            "clip": self.clip,
            "eps": self.eps,
            "clamp": self.clamp,
            "constant": self.constant,
        }

    def set_extra_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`get_extra_state`'s dict, checked like fresh statistics (nothing truncated or coerced).

        Raises:
            ValueError: a missing or ill-typed field, keys and bounds of different
                counts, bounds that are not 1-D, NaN / inf, ``max < min``.
        """
        if not isinstance(state, Mapping):
            raise ValueError(f"BoundsNormalize: a stored state must be a dict, got {type(state).__name__}.")
        for name in ("keys", "low", "high", "clip", "eps"):  # clamp / constant: absent before those options
            if name not in state:
                raise ValueError(f"BoundsNormalize: the stored state has no {name!r} (it has {sorted(state)}).")
        raw_keys, low, high = state["keys"], state["low"], state["high"]
        if not all(isinstance(v, (list, tuple)) for v in (raw_keys, low, high)) or not (
                len(raw_keys) == len(low) == len(high)):
            raise ValueError(f"BoundsNormalize: the stored state has {_count(raw_keys)} keys but {_count(low)} min "
                             f"and {_count(high)} max; expected one (min, max) per key.")
        keys = []
        for k in raw_keys:
            if isinstance(k, str) and k:
                keys.append(k)
            elif isinstance(k, (list, tuple)) and k and all(isinstance(p, str) and p for p in k):
                keys.append(tuple(k))
            else:
                raise ValueError(f"BoundsNormalize: a stored key must be a name or a list of names, got {k!r}.")
        for name, value in zip(("low", "high"), (low, high)):
            for k, v in zip(keys, value):
                if torch.as_tensor(v).ndim != 1:
                    raise ValueError(f"BoundsNormalize: the stored {name} of {k!r} must be 1-D (one per dim), "
                                     f"got shape {tuple(torch.as_tensor(v).shape)}.")
        clip, eps = state["clip"], state["eps"]
        clamp, constant = state.get("clamp"), state.get("constant", "zero")
        if not isinstance(clip, bool):
            raise ValueError(f"BoundsNormalize: the stored clip must be true or false, got {clip!r}.")
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0 <= eps < float("inf"):
            raise ValueError(f"BoundsNormalize: the stored eps must be a finite number >= 0, got {eps!r}.")
        if clamp is not None and (isinstance(clamp, bool) or not isinstance(clamp, (int, float)) or not clamp > 0):
            raise ValueError(f"BoundsNormalize: the stored clamp must be a number > 0 or null, got {clamp!r}.")
        if constant not in ("zero", "offset"):
            raise ValueError(f"BoundsNormalize: the stored constant must be 'zero' or 'offset', got {constant!r}.")
        self._set_stats({k: (lo, hi) for k, lo, hi in zip(keys, low, high)})  # shapes, NaN, max < min
        self.clip, self.eps = clip, float(eps)
        self.clamp = None if clamp is None else float(clamp)
        self.constant = constant

    def to_json(self) -> dict[str, Any]:
        """The stored state with plain lists: what a policy folder's ``normalizer.json`` holds."""
        st = self.get_extra_state()
        return {**st, "low": [t.tolist() for t in st["low"]], "high": [t.tolist() for t in st["high"]]}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, where: str = "normalizer.json") -> "BoundsNormalize":
        """A normaliser from :meth:`to_json`'s dict, checked (:meth:`set_extra_state`); errors name ``where``.

        Examples:
            >>> norm = BoundsNormalize({"action": (torch.zeros(2), torch.tensor([2.0, 4.0]))})
            >>> BoundsNormalize.from_json(norm.to_json()).unnormalize("action", torch.ones(2)).tolist()
            [2.0, 4.0]
        """
        out = cls()
        try:
            if isinstance(data, Mapping):
                data = {**data, **{k: [_numbers(v, k, where) for v in data[k]] for k in ("low", "high")
                                   if isinstance(data.get(k), (list, tuple))}}
            out.set_extra_state(data)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        return out

    # -- tensors ----------------------------------------------------------
    def _bounds(self, key: NestedKey, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = _as_key(key)
        if key not in self.keys:
            raise KeyError(f"BoundsNormalize: no statistics for {key!r}; known keys: {self.keys}.")
        i = self.keys.index(key)
        low, high = getattr(self, f"low_{i}"), getattr(self, f"high_{i}")
        if x.shape[-1] != low.shape[0]:
            raise ValueError(f"BoundsNormalize: {key!r} has last dim {x.shape[-1]}, statistics have {low.shape[0]}.")
        return low.to(x.device, x.dtype), high.to(x.device, x.dtype)

    def normalize(self, key: NestedKey, x: torch.Tensor) -> torch.Tensor:
        """``2 (x - min) / (max - min) - 1``, and ``0`` on constant dims."""
        low, high = self._bounds(key, x)
        span = high - low
        const = self._constant_dims(span)
        y = 2.0 * (x - low) / torch.where(const, torch.ones_like(span), span) - 1.0
        y = torch.where(const, x - low if self.constant == "offset" else torch.zeros_like(y), y)
        if self.clamp is not None:
            y = y.clamp(-self.clamp, self.clamp)
        return y.clamp(-1.0, 1.0) if self.clip else y

    def _constant_dims(self, span: torch.Tensor) -> torch.Tensor:
        return span < self.eps if self.constant == "offset" else span <= self.eps

    def unnormalize(self, key: NestedKey, y: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize` (constant dims return ``min``, or ``y + min`` with ``constant="offset"``)."""
        low, high = self._bounds(key, y)
        x = (y + 1.0) * 0.5 * (high - low) + low
        if self.constant == "offset":
            x = torch.where(self._constant_dims(high - low), y + low, x)
        return x

    # -- transform hooks ----------------------------------------------------
    def _apply_all(self, tensordict: TensorDictBase, inverse: bool) -> TensorDictBase:
        present = set(tensordict.keys(True, True))
        for key in self.keys:
            if key not in present:
                if inverse:  # the policy side usually only carries the chunk
                    continue
                raise KeyError(f"BoundsNormalize: key {key!r} missing from the batch; available: {sorted(map(str, present))}.")
            x = tensordict.get(key)
            if not torch.is_floating_point(x):
                raise TypeError(f"BoundsNormalize: {key!r} must be floating point, got {x.dtype}.")
            tensordict.set(key, self.unnormalize(key, x) if inverse else self.normalize(key, x))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply_all(tensordict, inverse=False)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply_all(next_tensordict, inverse=False)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply_all(tensordict, inverse=True)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(keys={self.keys}, clip={self.clip}, clamp={self.clamp}, constant={self.constant!r})"


#: the former name (the transform also does z-score): kept so existing code and checkpoints keep working
MinMaxNormalize = BoundsNormalize
