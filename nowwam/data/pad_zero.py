"""Zero the first dims of padded action-chunk steps (the authors' RoboCasa loader).

Their RoboCasa loader (github xmz111/NowWAM, ``training/robocasa_data.py``,
``action_chunk``) pads a chunk past the episode end with the last
(normalised) action and then zeroes its first 6 dims (the right wrist's
position and rotation part) on the padded steps. The loss masks padded steps
either way; with a flow head they still enter the expert as noisy inputs, so
their values matter. Run this after the normaliser.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY

__all__ = ["ZeroPaddedSteps"]


class ZeroPaddedSteps(Transform):
    """Set ``chunk[..., is_pad, :dims] = 0``.

    Args:
        dims: how many leading action dims are zeroed on padded steps (authors' RoboCasa: 6).
        chunk_key, pad_key: the chunk ``[*B, C, A]`` and its ``bool [*B, C]`` padding mask.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({ACTION_CHUNK_KEY: torch.ones(1, 2, 3), ACTION_IS_PAD_KEY: torch.tensor([[False, True]])}, [1])
        >>> ZeroPaddedSteps(2)(td)[ACTION_CHUNK_KEY].tolist()
        [[[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]]]
    """

    def __init__(self, dims: int, *, chunk_key: NestedKey = ACTION_CHUNK_KEY, pad_key: NestedKey = ACTION_IS_PAD_KEY) -> None:
        if not isinstance(dims, int) or dims < 0:
            raise ValueError(f"ZeroPaddedSteps: dims must be an int >= 0, got {dims!r}.")
        super().__init__(in_keys=[chunk_key, pad_key], out_keys=[chunk_key])
        self.dims = dims

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk, pad = (tensordict.get(k, None) for k in self.in_keys)
        if chunk is None or pad is None:
            raise KeyError(f"ZeroPaddedSteps: the batch needs {self.in_keys[0]!r} and {self.in_keys[1]!r}.")
        chunk = chunk.as_subclass(torch.Tensor).clone()
        pad = pad.as_subclass(torch.Tensor).to(torch.bool)
        if pad.shape != chunk.shape[:-1]:
            raise ValueError(f"ZeroPaddedSteps: padding mask {tuple(pad.shape)} does not fit the chunk {tuple(chunk.shape)}.")
        chunk[..., : self.dims] = chunk[..., : self.dims].masked_fill(pad.unsqueeze(-1), 0.0)
        tensordict.set(self.out_keys[0], chunk)
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
