"""Trivial chunk policies for smoke tests and harness checks, and the gripper post-processing of any policy."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

# re-exported: the wrapper moved down to data/gripper.py so training need not import eval
from nowwam.data.gripper import with_gripper_convention
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY

__all__ = ["ConstantChunkPolicy", "HoldStatePolicy", "RandomChunkPolicy", "with_gripper_convention"]


class ConstantChunkPolicy(TensorDictModuleBase):
    """Emits the same action for every step of a ``[*B, chunk, dim]`` chunk.

    Default: zero motion, gripper open (-1) -- the LIBERO no-op.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"state": torch.zeros(1, 8)}}, [1])
        >>> ConstantChunkPolicy(chunk_size=4)(td)["vla_action", "chunk"].shape
        torch.Size([1, 4, 7])
    """

    def __init__(self, action: torch.Tensor | None = None, *, chunk_size: int = 16, action_dim: int = 7):
        super().__init__()
        if action is None:
            action = torch.zeros(action_dim)
            action[-1] = -1.0
        self.register_buffer("action", torch.as_tensor(action, dtype=torch.float32))
        self.chunk_size = int(chunk_size)
        self.in_keys = [STATE_KEY]
        self.out_keys = [ACTION_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(STATE_KEY).shape[:-1]
        chunk = self.action.expand(*lead, self.chunk_size, self.action.shape[-1]).clone()
        tensordict.set(ACTION_CHUNK_KEY, chunk)
        return tensordict


class RandomChunkPolicy(ConstantChunkPolicy):
    """Uniform random actions in ``[-scale, scale]`` (seeded by ``torch.manual_seed``).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"state": torch.zeros(2, 8)}}, [2])
        >>> RandomChunkPolicy(chunk_size=3)(td)["vla_action", "chunk"].abs().max() <= 1
        tensor(True)
    """

    def __init__(self, *, scale: float = 1.0, chunk_size: int = 16, action_dim: int = 7):
        super().__init__(torch.zeros(action_dim), chunk_size=chunk_size, action_dim=action_dim)
        self.scale = float(scale)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(STATE_KEY).shape[:-1]
        chunk = (torch.rand(*lead, self.chunk_size, self.action.shape[-1]) * 2 - 1) * self.scale
        tensordict.set(ACTION_CHUNK_KEY, chunk)
        return tensordict


class HoldStatePolicy(TensorDictModuleBase):
    """Repeats the current state as every action of the chunk: holds the pose of absolute-joint robots.

    The no-op of RoboCasa GR1, whose 29-dim action is the joint targets in the
    layout of its 29-dim state.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"state": torch.arange(3.0).expand(1, 3)}}, [1])
        >>> HoldStatePolicy(chunk_size=2)(td)["vla_action", "chunk"].tolist()
        [[[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]]]
    """

    def __init__(self, *, chunk_size: int = 16):
        super().__init__()
        self.chunk_size = int(chunk_size)
        self.in_keys = [STATE_KEY]
        self.out_keys = [ACTION_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(STATE_KEY)
        tensordict.set(ACTION_CHUNK_KEY, state.unsqueeze(-2).expand(*state.shape[:-1], self.chunk_size, state.shape[-1]).clone())
        return tensordict
