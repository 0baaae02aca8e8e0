"""Precompute encoder outputs (VAE latents, text embeddings) once, on disk.

NowWAM trains on cached VAE latents and cached text-encoder states: the
frozen encoders would otherwise dominate each step. :func:`build_cache` runs
any encoder over a dataset's items once and stores the outputs in a
memory-mapped :class:`~tensordict.TensorDict`:

* **keyed**: the folder is chosen from ``(dataset fingerprint, cache_id,
  resolution, number of items)``, so changing the encoder (its ``cache_id``),
  the dataset or the resolution builds a new cache rather than reusing a
  stale one. ``cache_id`` is any string that identifies the encoder and its
  weights (e.g. ``"flux2-klein-4b-vae@<revision>"``); nowwam does not depend on
  a model class here.
* **resumable**: outputs are written in chunks of ``batch_size`` items; after
  each chunk ``progress.json`` is replaced atomically, so an interrupted build
  restarts at the first unfinished chunk.
* **verified**: opening a cache compares its recorded key with the expected
  one and refuses a mismatch (:class:`CacheMismatchError` names every
  differing field), an unfinished cache, or a damaged one.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.camera_images import concat_cameras
from nowwam.data.memmap_storage import DatasetMismatchError, load_memmap_checked, memmap_file_sizes, verify_memmap
from nowwam.folder_lock import exclusive
from nowwam.keys import IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY
from nowwam.progress_bar import progress_bar
from nowwam.safe_write import atomic_write, resolve_inside

__all__ = ["CacheKey", "CacheMismatchError", "LatentCache", "build_cache", "frame_pixels", "GatherFromTable"]

log = logging.getLogger(__name__)

_FORMAT_VERSION = 1
_META = "cache_meta.json"
_PROGRESS = "progress.json"
_DATA = "data"


class CacheMismatchError(RuntimeError):
    """A cache on disk is stale, unfinished, damaged, or for another key."""


@dataclass(frozen=True)
class CacheKey:
    """What a cache was computed from.

    Attributes:
        dataset_fingerprint: the source (e.g. :attr:`FrameDataset.fingerprint`).
        cache_id: identifies the encoder and its weights.
        resolution: the encoder's input resolution, e.g. ``(224, 448)``; use
            ``()`` for text.
        num_items: number of encoded items.
    """

    dataset_fingerprint: str
    cache_id: str
    resolution: tuple[int, ...]
    num_items: int

    def to_json(self) -> dict:
        d = asdict(self)
        d["resolution"] = list(self.resolution)
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "CacheKey":
        return cls(str(d["dataset_fingerprint"]), str(d["cache_id"]), tuple(int(x) for x in d["resolution"]), int(d["num_items"]))

    def folder_name(self) -> str:
        """Readable, collision-safe folder name."""
        return self._name(self.cache_id)

    def display_name(self) -> str:
        """The folder name with any absolute path in ``cache_id`` cut to its last component, for logs.

        ``cache_id`` often holds where the encoder's weights live; a log line shared with a
        colleague (a CI log, a cluster job's output) should not carry this machine's paths.
        The digest (of the whole key) still tells two caches apart.

        Examples:
            >>> CacheKey("fp", "Vae:/home/me/stack/vae:K4", (64, 128), 10).display_name()[:-17]
            'Vae_vae_K4-64x128'
        """
        return self._name(re.sub(r"(?<![A-Za-z0-9])(?:[A-Za-z]:)?[\\/][^:\s]*[\\/]", "", self.cache_id))

    def _name(self, label: str) -> str:
        """``<label as a slug>-<resolution>-<digest of the whole key>``."""
        digest = hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:16]
        slug = re.sub(r"[^A-Za-z0-9._-]+", "_", label)[:48]
        res = "x".join(map(str, self.resolution)) or "na"
        return f"{slug}-{res}-{digest}"

    def diff(self, other: "CacheKey") -> list[str]:
        """``"field: recorded X, expected Y"`` for every differing field."""
        a, b = self.to_json(), other.to_json()
        return [f"{k}: cache has {a[k]!r}, expected {b[k]!r}" for k in a if a[k] != b[k]]


def _write_json_atomic(path: Path, obj: Any) -> None:
    # a unique temp file and a rename: a link planted in a shared cache folder is never written through
    atomic_write(path, json.dumps(obj, indent=1), root=path.parent)


def _as_td(out: Any, n: int, out_key: NestedKey, cache_id: str) -> TensorDict:
    if isinstance(out, torch.Tensor):
        td = TensorDict({out_key: out}, batch_size=[out.shape[0]] if out.ndim else [])
    elif isinstance(out, TensorDictBase):
        td = out.to_tensordict() if out.batch_size else TensorDict(dict(out.items()), batch_size=[n])
    elif isinstance(out, Mapping):
        td = TensorDict(dict(out), batch_size=[n])
    else:
        raise TypeError(f"build_cache: encoder {cache_id!r} returned {type(out).__name__}; expected a Tensor, dict or TensorDict.")
    if td.batch_size[:1] != torch.Size([n]):
        raise ValueError(f"build_cache: encoder {cache_id!r} returned a batch of {tuple(td.batch_size)} for {n} inputs.")
    td = td.cpu()
    for key, value in td.items(True, True):
        if torch.is_floating_point(value) and not torch.isfinite(value).all():
            raise ValueError(f"build_cache: encoder {cache_id!r} produced NaN/inf at {key!r}.")
    return td


class LatentCache:
    """An opened, verified cache: :attr:`data` is a memory-mapped ``[N]`` TensorDict.

    Args:
        path: the cache folder.
        expect: if given, the cache's recorded key must equal it.

    Raises:
        CacheMismatchError: key mismatch (naming each differing field),
            unfinished build, damaged files.
    """

    def __init__(self, path: str | os.PathLike, expect: CacheKey | None = None) -> None:
        self.path = Path(path)
        meta_path = self.path / _META
        if not meta_path.is_file():
            raise CacheMismatchError(f"LatentCache: {meta_path} not found; {self.path} is not a cache.")
        try:
            meta = json.loads(meta_path.read_text())
            self.key = CacheKey.from_json(meta["key"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise CacheMismatchError(f"LatentCache: damaged metadata {meta_path}: {err}.") from err
        if meta.get("format_version") != _FORMAT_VERSION:
            raise CacheMismatchError(f"LatentCache: {meta_path} has format_version {meta.get('format_version')}, expected {_FORMAT_VERSION}.")
        if expect is not None and self.key != expect:
            raise CacheMismatchError(f"LatentCache: {self.path} was built for another input: " + "; ".join(self.key.diff(expect)) + ". Rebuild it (build_cache(..., rebuild=True)) or point to the right cache.")
        done = _read_done(self.path)
        if done < self.key.num_items:
            raise CacheMismatchError(f"LatentCache: {self.path} is unfinished ({done}/{self.key.num_items} items); run build_cache again to resume it.")
        if "files" not in meta:
            raise CacheMismatchError(f"LatentCache: {meta_path} records no data files; the build did not finish.")
        try:
            verify_memmap(self.path / _DATA, meta["files"], f"LatentCache {self.path}")
            self.data = load_memmap_checked(self.path / _DATA, f"LatentCache {self.path}")
        except DatasetMismatchError as err:  # already names the file and what is wrong with it
            raise CacheMismatchError(f"LatentCache: cannot load {self.path / _DATA}: {err}") from err
        except Exception as err:
            raise CacheMismatchError(f"LatentCache: cannot load {self.path / _DATA} (damaged?): {type(err).__name__}: {err}") from err
        if self.data.batch_size[:1] != torch.Size([self.key.num_items]):
            raise CacheMismatchError(f"LatentCache: {self.path / _DATA} holds {tuple(self.data.batch_size)} items, metadata says {self.key.num_items}.")

    def __len__(self) -> int:
        return self.key.num_items

    def __repr__(self) -> str:
        return f"{type(self).__name__}(path={str(self.path)!r}, key={self.key}, keys={sorted(map(str, self.data.keys(True, True)))})"


def _read_done(path: Path) -> int:
    p = path / _PROGRESS
    if not p.is_file():
        return 0
    resolve_inside(p, path, "cache progress file")
    try:
        return int(json.loads(p.read_text())["done"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise CacheMismatchError(f"LatentCache: damaged progress file {p}: {err}.") from err


def build_cache(
    root: str | os.PathLike,
    inputs: Sequence | torch.Tensor | Callable[[int, int], Any],
    encode: Callable[[Any], Any],
    *,
    cache_id: str,
    dataset_fingerprint: str,
    resolution: Sequence[int] = (),
    num_items: int | None = None,
    batch_size: int = 32,
    out_key: NestedKey = LATENT_KEY,
    rebuild: bool = False,
    progress: bool = True,
) -> LatentCache:
    """Encode every item once into ``root/<folder for the key>``, or reuse it.

    Args:
        root: parent folder of all caches.
        inputs: the items: a tensor or sequence sliced as ``inputs[i:j]``, or a
            callable ``(i, j) -> batch`` (e.g. :func:`frame_pixels`).
        encode: ``batch -> Tensor [b, ...]`` (stored at ``out_key``) or a
            ``dict`` / TensorDict of ``[b, ...]`` tensors (stored as is).
            Called under ``torch.no_grad()``.
        cache_id: string identifying the encoder and its weights.
        dataset_fingerprint: identifies the items' source.
        resolution: input resolution, part of the key.
        num_items: number of items (default ``len(inputs)``).
        batch_size: items per encoder call and per resumable chunk.
        out_key: key for tensor outputs. Defaults to ``("observation", "latent")``.
        rebuild: delete an existing cache for this key and start over.
        progress: show a tqdm bar.

    Returns:
        the verified :class:`LatentCache`.

    Examples:
        >>> import tempfile
        >>> calls = []
        >>> def enc(x):
        ...     calls.append(len(x)); return x * 2
        >>> kw = dict(cache_id="double", dataset_fingerprint="toy", batch_size=4, progress=False)
        >>> root = tempfile.mkdtemp()
        >>> cache = build_cache(root, torch.arange(10.0).unsqueeze(-1), enc, **kw)
        >>> cache.data["observation", "latent"][-1].tolist(), calls
        ([18.0], [4, 4, 2])
        >>> _ = build_cache(root, torch.arange(10.0).unsqueeze(-1), enc, **kw); calls   # reused
        [4, 4, 2]
    """
    if num_items is None:
        if callable(inputs) and not isinstance(inputs, torch.Tensor):
            raise ValueError("build_cache: num_items is required when inputs is a callable.")
        num_items = len(inputs)
    if num_items < 1:
        raise ValueError(f"build_cache: nothing to encode (num_items={num_items}).")
    if batch_size < 1:
        raise ValueError(f"build_cache: batch_size must be >= 1, got {batch_size}.")
    key = CacheKey(dataset_fingerprint, cache_id, tuple(int(r) for r in resolution), int(num_items))
    path = Path(root) / key.folder_name()
    if not rebuild:
        # A finished cache is read without the lock, so one on read-only storage (or another
        # user's) is reusable; only building takes the lock, and looks again inside it.
        finished = _finished_cache(path, key)
        if finished is not None:
            log.info("reusing the latent cache %s (%d items)", path, len(finished))
            return finished
    with exclusive(path, "latent cache"):  # torchrun ranks / concurrent runs: one encodes, the rest reuse
        return _build_cache(path, key, inputs, encode, num_items=num_items, batch_size=batch_size, out_key=out_key,
                            cache_id=cache_id, rebuild=rebuild, progress=progress)


def _finished_cache(path: Path, key: CacheKey) -> LatentCache | None:
    """The cache at ``path`` if its build finished (verified for ``key``), else ``None``."""
    try:
        meta = json.loads((path / _META).read_text())
    except (OSError, ValueError):
        return None  # absent, or being written: the locked path decides
    if not isinstance(meta, dict) or "files" not in meta:
        return None
    try:
        if _read_done(path) < key.num_items:
            return None
    except CacheMismatchError:
        return None
    return LatentCache(path, expect=key)  # a cache of another key is refused here as inside the lock


def _build_cache(path, key, inputs, encode, *, num_items, batch_size, out_key, cache_id, rebuild, progress) -> LatentCache:
    if rebuild and path.exists():
        shutil.rmtree(path)
    done = 0
    if (path / _META).is_file():
        recorded = CacheKey.from_json(json.loads((path / _META).read_text())["key"])
        if recorded != key:
            raise CacheMismatchError(f"build_cache: {path} holds a cache for another key: " + "; ".join(recorded.diff(key)) + ". Pass rebuild=True to replace it.")
        done = _read_done(path)
        if done >= num_items:
            if "files" not in json.loads((path / _META).read_text()):
                # killed after the last chunk but before the final metadata
                _write_json_atomic(path / _META, {"format_version": _FORMAT_VERSION, "key": key.to_json(), "files": memmap_file_sizes(path / _DATA)})
            log.info("reusing the latent cache %s (%d items)", path, num_items)
            return LatentCache(path, expect=key)
        log.info("resuming the latent cache %s at item %d of %d", path, done, num_items)
    else:
        if path.exists():
            shutil.rmtree(path)  # leftovers of a build that never wrote its metadata
        path.mkdir(parents=True)
        _write_json_atomic(path / _META, {"format_version": _FORMAT_VERSION, "key": key.to_json()})
    if (path / _DATA).is_symlink():
        # the encoder's outputs are written into these files: never into a folder a link points to
        raise CacheMismatchError(f"build_cache: {path / _DATA} is a symlink (to {os.readlink(path / _DATA)}); "
                                 "an unfinished cache must hold its own files. Pass rebuild=True to start it over.")

    def _slice(i: int, j: int) -> Any:
        return inputs(i, j) if callable(inputs) and not isinstance(inputs, torch.Tensor) else inputs[i:j]

    data = None
    if done > 0:
        try:
            data = load_memmap_checked(path / _DATA, f"build_cache: the unfinished cache {path}")
        except DatasetMismatchError as err:
            raise CacheMismatchError(f"{err}. Pass rebuild=True to start it over.") from err
    bar = None
    if progress:  # named by the key's folder name: no machine path from the cache_id in a log
        bar = progress_bar(total=num_items, initial=done, desc=f"caching {key.display_name()}", unit="item")
    try:
        with torch.no_grad():
            for i in range(done, num_items, batch_size):
                j = min(i + batch_size, num_items)
                out = _as_td(encode(_slice(i, j)), j - i, out_key, cache_id)
                if data is None:
                    data = out[0].expand(num_items).memmap_like(path / _DATA)
                else:
                    expected = {k: (tuple(v.shape[1:]), v.dtype) for k, v in data.items(True, True)}
                    got = {k: (tuple(v.shape[1:]), v.dtype) for k, v in out.items(True, True)}
                    if got != expected:
                        raise CacheMismatchError(f"build_cache: encoder {cache_id!r} output {got} at items {i}:{j} differs from the cache layout {expected} in {path}.")
                data[i:j] = out
                # data first, then the progress mark: a kill between the two
                # only redoes this chunk.
                _write_json_atomic(path / _PROGRESS, {"done": j})
                if bar is not None:
                    bar.update(j - i)
    finally:
        if bar is not None:
            bar.close()
    del data
    _write_json_atomic(path / _META, {"format_version": _FORMAT_VERSION, "key": key.to_json(), "files": memmap_file_sizes(path / _DATA)})
    log.info("built the latent cache %s (%d items of %r)", path, num_items, cache_id)
    return LatentCache(path, expect=key)


def frame_pixels(dataset: Any, size: int = 224, keys: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY)) -> Callable[[int, int], torch.Tensor]:
    """Cache inputs for a :class:`~nowwam.data.FrameDataset`: frames ``i:j`` as the VAE sees them.

    Returns a callable ``(i, j) -> float [j - i, 3, size, 2 * size]`` in
    ``[-1, 1]`` (the two cameras resized and side by side, via
    :func:`nowwam.camera_images.concat_cameras`); the matching
    ``resolution`` for :func:`build_cache` is ``(size, 2 * size)``.
    """
    for k in keys:
        if k not in dataset.data.keys(True, True):
            raise KeyError(f"frame_pixels: dataset {dataset.path} has no camera {k!r}.")
    agent, wrist = (dataset.data.get(k) for k in keys)

    def _get(i: int, j: int) -> torch.Tensor:
        return concat_cameras(agent[i:j].as_subclass(torch.Tensor), wrist[i:j].as_subclass(torch.Tensor), size=size)

    return _get


class GatherFromTable(Transform):
    """Copy rows of a per-item table into each sample, by an index key.

    For caches that are per *task* rather than per frame (text embeddings):
    ``table`` is ``[num_tasks]`` and every sampled frame gets the row of its
    ``task_index``.

    Args:
        table: a ``[M]`` TensorDict (e.g. ``LatentCache.data``).
        index_key: integer key in the batch. Defaults to ``"task_index"``.

    Examples:
        >>> table = TensorDict({("observation", "text_embeds"): torch.arange(6.0).view(3, 2)}, [3])
        >>> td = TensorDict({"task_index": torch.tensor([2, 0])}, [2])
        >>> GatherFromTable(table)(td)["observation", "text_embeds"].tolist()
        [[4.0, 5.0], [0.0, 1.0]]
    """

    def __init__(self, table: TensorDictBase, index_key: NestedKey = "task_index") -> None:
        keys = list(table.keys(True, True))
        super().__init__(in_keys=[index_key], out_keys=keys)
        self.table = table

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.in_keys[0], None)
        if index is None:
            raise KeyError(f"GatherFromTable: missing index key {self.in_keys[0]!r}.")
        m = self.table.batch_size[0]
        if index.numel() and (index.min() < 0 or index.max() >= m):
            raise IndexError(f"GatherFromTable: indices outside [0, {m}) at {self.in_keys[0]!r}.")
        rows = self.table[index.reshape(-1)].to_tensordict()
        rows = rows.reshape(*index.shape)
        for key, value in rows.items(True, True):
            tensordict.set(key, value.as_subclass(torch.Tensor) if hasattr(value, "as_subclass") else value)
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
