"""Action chunks, padding and delta actions."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import DeltaActions, action_chunks
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY


@pytest.mark.parametrize("t", [1, 3, 16, 40])
def test_chunks_match_reference_loop(t):
    a = torch.randn(t, 7)
    chunk, is_pad = action_chunks(a, 16)
    for i in range(t):
        for k in range(16):
            assert is_pad[i, k] == (i + k >= t)
            assert torch.equal(chunk[i, k], a[min(i + k, t - 1)])
    zero, zpad = action_chunks(a, 16, pad="zero")
    assert torch.equal(zpad, is_pad)
    assert (zero[is_pad] == 0).all() and torch.equal(zero[~is_pad], chunk[~is_pad])


def test_chunk_errors():
    with pytest.raises(ValueError, match="pad must be"):
        action_chunks(torch.zeros(2, 3), 4, pad="edge")
    with pytest.raises(ValueError, match="empty episode"):
        action_chunks(torch.zeros(0, 3), 4)
    with pytest.raises(ValueError, match=r"\[T, A\]"):
        action_chunks(torch.zeros(2, 3, 1), 4)


def test_delta_actions_roundtrip_and_mask():
    td = TensorDict({ACTION_CHUNK_KEY: torch.randn(4, 16, 7), STATE_KEY: torch.randn(4, 8)}, [4])
    t = DeltaActions(6)
    out = t(td.clone())
    assert torch.allclose(out[ACTION_CHUNK_KEY][..., :6], td[ACTION_CHUNK_KEY][..., :6] - td[STATE_KEY][:, None, :6])
    assert torch.equal(out[ACTION_CHUNK_KEY][..., 6], td[ACTION_CHUNK_KEY][..., 6])  # gripper stays absolute
    assert torch.allclose(t.inv(out.clone())[ACTION_CHUNK_KEY], td[ACTION_CHUNK_KEY], atol=1e-6)
    explicit = DeltaActions([True, False, True, False, False, False, False])
    out = explicit(td.clone())
    assert torch.equal(out[ACTION_CHUNK_KEY][..., 1], td[ACTION_CHUNK_KEY][..., 1])
    with pytest.raises(ValueError, match="mask has 7 dims but the action has 5"):
        explicit(TensorDict({ACTION_CHUNK_KEY: torch.zeros(2, 3, 5), STATE_KEY: torch.zeros(2, 8)}, [2]))
    with pytest.raises(KeyError, match="needs"):
        t(TensorDict({ACTION_CHUNK_KEY: torch.zeros(2, 3, 7)}, [2]))
