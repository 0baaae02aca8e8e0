"""A replay-buffer sampler whose batches are a pure function of (seed, step).

Exact resume and multi-process training both follow from that: the batch
drawn at step ``k`` does not depend on what happened before. Inside
:func:`nowwam.batch_slice.batch_slice` (the trainer opens it on every rank)
the sampler returns only that rank's rows of the global batch, so each rank
reads and transforms only its own slice.
"""
from __future__ import annotations

from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler

from nowwam.batch_slice import current_slice

__all__ = ["EpochShuffleSampler"]


class EpochShuffleSampler(Sampler):
    """Shuffled epochs (without replacement) over the storage, seeded per epoch.

    Args:
        seed: base seed; epoch ``e`` uses the permutation of ``seed + e``.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from tensordict import TensorDict
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10), sampler=EpochShuffleSampler(seed=0), batch_size=4)
        >>> _ = rb.extend(TensorDict({"i": torch.arange(10)}, [10]))
        >>> a = rb.sample()["i"]; state = rb.sampler.state_dict(); b = rb.sample()["i"]
        >>> rb.sampler.load_state_dict(state); torch.equal(rb.sample()["i"], b)
        True
    """

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.seed = int(seed)
        self.draws = 0  # global samples consumed so far

    def _perm(self, epoch: int, n: int) -> torch.Tensor:
        return torch.randperm(n, generator=torch.Generator().manual_seed(self.seed + epoch))

    def global_indices(self, n: int, batch_size: int) -> torch.Tensor:
        """Indices of the next global batch (advances the position)."""
        out = []
        pos = self.draws
        while len(out) < batch_size:
            epoch, offset = divmod(pos, n)
            take = min(batch_size - len(out), n - offset)
            out.extend(self._perm(epoch, n)[offset : offset + take].tolist())
            pos += take
        self.draws = pos
        return torch.tensor(out, dtype=torch.long)

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """The next global batch's indices, or its current slice's rows (see :mod:`nowwam.batch_slice`)."""
        n = len(storage)
        if n == 0:
            raise RuntimeError("EpochShuffleSampler: cannot sample from an empty storage.")
        idx = self.global_indices(n, batch_size)
        sl = current_slice()
        if sl is not None and sl.size == batch_size:
            idx = idx[sl.start : sl.stop]
        return idx, {}

    def _empty(self) -> None:
        self.draws = 0

    def state_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "draws": self.draws}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.seed = int(state_dict["seed"])
        self.draws = int(state_dict["draws"])

    def dumps(self, path) -> None:
        torch.save(self.state_dict(), f"{path}/sampler_state.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(f"{path}/sampler_state.pt", weights_only=True))
