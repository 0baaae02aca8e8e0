"""offset_frame_index: the frame k steps away inside its own episode, on the real dataset layout."""
from __future__ import annotations

import pytest
import torch

from nowwam.data import offset_frame_index


def brute_force(episodes, offset):
    out = {}
    for ep in episodes:
        s, t = ep["start"], ep["length"]
        for i in range(s, s + t):
            out[i] = min(max(i + offset, s), s + t - 1)
    return [out[i] for i in range(len(out))]


@pytest.mark.parametrize("offset", [0, 1, 3, 16, 100, -1, -16])
def test_matches_brute_force_on_unordered_episodes_of_mixed_lengths(offset):
    lengths = [5, 1, 17, 2, 30]
    starts = torch.tensor([0, *lengths]).cumsum(0)[:-1].tolist()
    episodes = [{"start": s, "length": t} for s, t in zip(starts, lengths)]
    shuffled = [episodes[i] for i in (3, 0, 4, 2, 1)]  # the table need not be sorted
    idx = offset_frame_index(shuffled, offset, num_frames=sum(lengths))
    assert idx.dtype == torch.long
    assert idx.tolist() == brute_force(episodes, offset)


def test_never_crosses_an_episode_boundary():
    episodes = [{"start": 0, "length": 20}, {"start": 20, "length": 20}]
    idx = offset_frame_index(episodes, 16)
    assert idx[:20].max() == 19 and idx[20:].min() == 36


@pytest.mark.parametrize(
    "episodes, n, match",
    [
        ([{"start": 0, "length": 3}, {"start": 2, "length": 3}], None, "overlaps"),
        ([{"start": 0, "length": 3}, {"start": 4, "length": 3}], None, "uncovered"),
        ([{"start": 0, "length": 3}], 5, "cover 3 frames, the dataset has 5"),
        ([{"start": 0, "length": 3}], 2, "past the dataset"),
        ([{"start": 0, "length": 0}], None, "length >= 1"),
        ([{"start": 0}], None, "needs int 'start' and 'length'"),
    ],
)
def test_bad_episode_tables_are_refused_with_the_row(episodes, n, match):
    with pytest.raises(ValueError, match=match):
        offset_frame_index(episodes, 1, num_frames=n)


def test_offset_must_be_an_int():
    with pytest.raises(TypeError, match="offset must be an int"):
        offset_frame_index([{"start": 0, "length": 2}], 1.5)
