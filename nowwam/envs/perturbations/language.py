"""Language perturbation (LIBERO-Plus "Language"): substitute the instruction."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.keys import INSTRUCTION_KEY

__all__ = ["LanguagePerturbation"]


class LanguagePerturbation(Transform):
    """Replace the instruction by one drawn (seeded, once per episode) from a provided list.

    Args:
        instructions: candidate rewrites, either a list used for every task or
            a mapping ``{original instruction: [rewrites]}`` (an episode whose
            instruction is not in the mapping raises, so typos do not silently
            evaluate the clean task).
        seed: seed of the draw.
        key: instruction entry.

    Examples:
        >>> from tensordict import TensorDict
        >>> t = LanguagePerturbation(["grab the bowl"], seed=0)
        >>> td = TensorDict({"language_instruction": "pick up the bowl"})
        >>> t._reset(td, td.clone())["language_instruction"]
        'grab the bowl'
    """

    def __init__(self, instructions: Sequence[str] | Mapping[str, Sequence[str]], *, seed: int | None = 0, key: NestedKey = INSTRUCTION_KEY, level: int | None = None):
        super().__init__(in_keys=[key], out_keys=[key])
        if isinstance(instructions, Mapping):
            if not instructions or not all(len(v) for v in instructions.values()):
                raise ValueError("instructions mapping must give at least one rewrite per instruction")
            self.instructions = {k: [str(x) for x in v] for k, v in instructions.items()}
        else:
            if isinstance(instructions, str) or not len(instructions):
                raise ValueError("instructions must be a non-empty list of strings (or a mapping)")
            self.instructions = [str(x) for x in instructions]
        self._rng = np.random.default_rng(seed)
        self.current: str | None = None
        self.original: str | None = None

    def _pick(self, original: str) -> str:
        if isinstance(self.instructions, dict):
            if original not in self.instructions:
                raise KeyError(f"no rewrites for instruction {original!r}; known: {sorted(self.instructions)[:5]}...")
            pool = self.instructions[original]
        else:
            pool = self.instructions
        return pool[int(self._rng.integers(len(pool)))]

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        original = tensordict_reset.get(self.in_keys[0])
        self.original = getattr(original, "data", original)
        self.current = self._pick(self.original)
        tensordict_reset.set_non_tensor(self.out_keys[0], self.current)
        return tensordict_reset

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.current is not None and self.in_keys[0] in tensordict.keys(True):
            tensordict.set_non_tensor(self.out_keys[0], self.current)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)
