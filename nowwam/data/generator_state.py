"""Checkpointing a module's own ``torch.Generator``, for the augmentations that draw from one."""
from __future__ import annotations

import torch

__all__ = ["GeneratorState"]


class GeneratorState:
    """Mixin: ``self.generator`` (or None) travels in the module's ``state_dict`` as extra state.

    A resumed run then draws the same augmentations as an uninterrupted one. Put it before the
    ``nn.Module`` base (``class ImageAugment(GeneratorState, Transform)``).

    Examples:
        >>> class Noisy(GeneratorState, torch.nn.Module):
        ...     def __init__(self, seed):
        ...         super().__init__()
        ...         self.generator = torch.Generator().manual_seed(seed)
        >>> a, b = Noisy(0), Noisy(1)
        >>> _ = torch.rand(3, generator=a.generator)
        >>> b.load_state_dict(a.state_dict())
        <All keys matched successfully>
        >>> torch.equal(torch.rand(2, generator=a.generator), torch.rand(2, generator=b.generator))
        True
    """

    generator: torch.Generator | None

    def get_extra_state(self) -> dict:
        return {"generator": self.generator.get_state()} if self.generator is not None else {}

    def set_extra_state(self, state: dict) -> None:
        if state.get("generator") is not None:
            self.generator = self.generator or torch.Generator()
            self.generator.set_state(state["generator"])
