"""z-score normalisation through MinMaxNormalize (bounds mean -+ std), optionally on chosen dims only."""
from types import SimpleNamespace

import pytest
import torch

from nowwam.data.normalize import NORMALIZER_RULES, NORMALIZER_STATISTIC, MinMaxNormalize
from nowwam.keys import STATE_KEY


def _dataset(x: torch.Tensor):
    stats = {"observation.state": {"min": x.min(0).values.tolist(), "max": x.max(0).values.tolist(),
                                   "mean": x.mean(0).tolist(), "std": x.std(0, unbiased=False).tolist()}}
    return SimpleNamespace(stats=stats)


def test_zscore_on_chosen_dims_round_trips_and_leaves_the_rest():
    x = torch.randn(500, 12) * torch.arange(1, 13) + 3.0
    dims = [0, 1, 2, 9, 10, 11]
    norm = MinMaxNormalize.from_dataset(_dataset(x), {STATE_KEY: STATE_KEY}, statistic=NORMALIZER_STATISTIC["zscore"],
                                        dims={STATE_KEY: dims}, **NORMALIZER_RULES["zscore"])
    y = norm.normalize(STATE_KEY, x)
    assert torch.allclose(y[:, dims].mean(0), torch.zeros(6), atol=1e-4)
    assert torch.allclose(y[:, dims].std(0, unbiased=False), torch.ones(6), atol=1e-4)
    other = [d for d in range(12) if d not in dims]
    assert torch.allclose(y[:, other], x[:, other], atol=1e-5)  # untouched
    assert torch.allclose(norm.unnormalize(STATE_KEY, y), x, atol=1e-4)
    # the checkpoint form restores the same normaliser (export / bundle reuse it unchanged)
    again = MinMaxNormalize()
    again.load_state_dict(norm.state_dict())
    assert torch.allclose(again.normalize(STATE_KEY, x), y)


def test_bad_statistic_or_dims():
    ds = _dataset(torch.randn(10, 3))
    with pytest.raises(ValueError, match="statistic"):
        MinMaxNormalize.from_dataset(ds, {STATE_KEY: STATE_KEY}, statistic="mean")
    with pytest.raises(ValueError, match="out of range"):
        MinMaxNormalize.from_dataset(ds, {STATE_KEY: STATE_KEY}, statistic="zscore", dims={STATE_KEY: [3]})
