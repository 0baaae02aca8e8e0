"""Which rows of the global batch this process builds: per-rank batch slices that equal the global batch.

With ``torchrun``, every rank trains on its own slice ``[start, stop)`` of a
global batch of ``size`` rows that is a pure function of ``(seed, step)``.
Reading and transforming the whole global batch on every rank and keeping
a slice would cost ``world_size`` times the data work (and the online
augmentation + VAE encode), so instead the trainer opens
:func:`batch_slice` around the sampling, the batch transform and the noising,
and the random pieces of that pipeline ask :func:`draw_global`:

* the sampler (:class:`~nowwam.training.EpochShuffleSampler`) computes the
  global indices and returns only the slice's, so the storage reads and the
  replay buffer's transforms only touch the slice's rows;
* every per-sample random draw (noise levels and noise of the noisers, the
  augmentation's coin and parameters, the cached-variant pick) is drawn for
  all ``size`` rows from its generator and sliced, so the generator advances
  exactly as in one process and each row gets the values it would get there.

Drawing the random numbers of the whole batch is cheap (a few numbers per
row; the noise tensors are latent-sized); the expensive per-row work is not
repeated. The concatenation of the slices of all ranks equals the
one-process batch (``tests/test_batch_slice.py``).

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> full = torch.rand(4, generator=g)
    >>> g = torch.Generator().manual_seed(0)
    >>> with batch_slice(2, 4, 4):
    ...     part = draw_global(lambda n: torch.rand(n, generator=g), 2)
    >>> torch.equal(part, full[2:4])
    True
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Callable, Iterator

import torch

__all__ = ["BatchSlice", "batch_slice", "current_slice", "draw_global"]


@dataclass(frozen=True)
class BatchSlice:
    """Rows ``[start, stop)`` of a global batch of ``size`` rows."""

    start: int
    stop: int
    size: int

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.stop <= self.size:
            raise ValueError(f"BatchSlice: need 0 <= start < stop <= size, got [{self.start}, {self.stop}) of "
                             f"{self.size}")

    @property
    def rows(self) -> int:
        return self.stop - self.start


# A plain module global, not a ContextVar: torch.compile(fullgraph=True) traces a global read (and guards on it),
# but cannot trace ContextVar.get, and the noisers call draw_global inside the compiled training step.
_CURRENT: BatchSlice | None = None


def current_slice() -> BatchSlice | None:
    """The slice being built (None outside :func:`batch_slice`: the whole batch)."""
    return _CURRENT


@contextlib.contextmanager
def batch_slice(start: int, stop: int, size: int) -> Iterator[BatchSlice]:
    """Build rows ``[start, stop)`` of a ``size``-row global batch inside this block (nestable; one per process)."""
    global _CURRENT
    previous, _CURRENT = _CURRENT, BatchSlice(start, stop, size)
    try:
        yield _CURRENT
    finally:
        _CURRENT = previous


def draw_global(draw: Callable[[int], torch.Tensor], n: int) -> torch.Tensor:
    """``draw(n)``, or inside a slice of ``n`` rows: ``draw(size)[start:stop]``.

    ``draw(k)`` must return ``k`` rows (dim 0) of per-row draws. A draw of
    another row count than the slice's (e.g. a batch that is not the sliced
    one) is left alone.
    """
    sl = _CURRENT
    if sl is None or n != sl.rows or sl.rows == sl.size:
        return draw(n)
    return draw(sl.size)[sl.start : sl.stop]
