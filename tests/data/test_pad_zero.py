"""Padded chunk steps zeroed in their first dims after normalisation, as the authors' RoboCasa loader
(github xmz111/NowWAM, training/robocasa_data.py ``action_chunk``: last action repeated, then ``chunk[padding, :6] = 0``)."""
import torch
from tensordict import TensorDict

from nowwam.data.pad_zero import ZeroPaddedSteps
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY
from nowwam.training.config import PRESETS


def test_zeroes_the_first_dims_of_padded_steps_only():
    chunk = torch.arange(2 * 4 * 8, dtype=torch.float32).view(2, 4, 8) + 1
    pad = torch.tensor([[False, False, True, True], [False] * 4])
    out = ZeroPaddedSteps(6)(TensorDict({ACTION_CHUNK_KEY: chunk.clone(), ACTION_IS_PAD_KEY: pad}, [2]))[ACTION_CHUNK_KEY]
    assert (out[0, 2:, :6] == 0).all() and torch.equal(out[0, 2:, 6:], chunk[0, 2:, 6:])
    assert torch.equal(out[0, :2], chunk[0, :2]) and torch.equal(out[1], chunk[1])


def test_presets():
    assert PRESETS["robocasa_authors"]().data.pad_zero_dims == 6
    assert PRESETS["libero_authors"]().data.pad_zero_dims == 0
