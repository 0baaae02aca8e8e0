"""Min/max normalisation: range, constant dims, checkpoint round trip."""
from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import MinMaxNormalize, build_frame_dataset, compute_min_max
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY, STATE_KEY


def _dataset(tmp_path):
    a = torch.randn(30, 7) * 3
    a[:, 6] = 1.0  # a constant (never-moving) gripper dim
    eps = [({ACTION_KEY: a[:20], STATE_KEY: torch.randn(20, 8)}, 0), ({ACTION_KEY: a[20:], STATE_KEY: torch.randn(10, 8)}, 0)]
    return build_frame_dataset(eps, total_frames=30, out_dir=tmp_path / "ds", tasks=["t"], fingerprint="f")


def test_normalised_batches_in_range_and_constant_dims(tmp_path):
    ds = _dataset(tmp_path)
    norm = MinMaxNormalize.from_dataset(ds)
    rb = ds.replay_buffer(batch_size=30, transform=norm)
    batch = rb.sample()
    for key in (ACTION_KEY, STATE_KEY, ACTION_CHUNK_KEY):
        assert batch[key].min() >= -1 - 1e-6 and batch[key].max() <= 1 + 1e-6 and torch.isfinite(batch[key]).all()
    assert (batch[ACTION_KEY][:, 6] == 0).all()
    full = norm(ds.data[:].to_tensordict())
    assert full[ACTION_KEY][:, :6].min(0).values.allclose(torch.full((6,), -1.0))
    assert full[ACTION_KEY][:, :6].max(0).values.allclose(torch.ones(6))
    back = norm.inv(full.select(ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY))
    assert torch.allclose(back[ACTION_CHUNK_KEY], ds.data[ACTION_CHUNK_KEY].as_subclass(torch.Tensor), atol=1e-5)


def test_state_dict_roundtrip_through_a_file(tmp_path):
    ds = _dataset(tmp_path)
    norm = MinMaxNormalize.from_dataset(ds, clip=True)
    torch.save({"normalizer": norm.state_dict()}, tmp_path / "ckpt.pt")
    fresh = MinMaxNormalize()
    fresh.load_state_dict(torch.load(tmp_path / "ckpt.pt")["normalizer"])
    assert fresh.keys == norm.keys and fresh.clip
    y = torch.rand(5, 16, 7) * 2 - 1
    assert torch.equal(fresh.unnormalize(ACTION_CHUNK_KEY, y), norm.unnormalize(ACTION_CHUNK_KEY, y))
    assert (fresh.unnormalize(ACTION_CHUNK_KEY, y)[..., 6] == 1.0).all()  # constant dim -> its value


def test_compute_min_max_and_errors():
    td = TensorDict({"x": torch.tensor([[1.0, 2.0], [3.0, 2.0]])}, [2])
    stats = compute_min_max(td, ["x"])
    norm = MinMaxNormalize(stats)
    assert norm(td.clone())["x"].tolist() == [[-1.0, 0.0], [1.0, 0.0]]
    with pytest.raises(ValueError, match="max < min"):
        MinMaxNormalize({"x": (torch.ones(2), torch.zeros(2))})
    with pytest.raises(ValueError, match="NaN"):
        MinMaxNormalize({"x": (torch.tensor([float("nan")]), torch.ones(1))})
    with pytest.raises(KeyError, match="'x' missing"):
        norm(TensorDict({"y": torch.zeros(2, 2)}, [2]))
    with pytest.raises(ValueError, match="last dim 3"):
        norm.normalize("x", torch.zeros(3))
    with pytest.raises(KeyError, match="no statistics"):
        MinMaxNormalize.from_dataset(type("D", (), {"stats": {}})(), {"x": "x"})


def test_authors_rules_clamp_and_offset_constant_dims():
    from nowwam.data.normalize import NORMALIZER_RULES

    lo, hi = torch.tensor([0.0, 1.0, 2.0]), torch.tensor([1.0, 1.00005, 2.0])  # dim 1: range 5e-5 < 1e-4
    norm = MinMaxNormalize({"a": (lo, hi)}, **NORMALIZER_RULES["minmax_clamped"])
    x = torch.tensor([[10.0, 1.00002, 2.5], [-10.0, 1.0, 2.0]])
    y = norm.normalize("a", x)
    assert y[:, 0].tolist() == [5.0, -5.0]  # clamped to [-5, 5]
    assert torch.allclose(y[:, 1], x[:, 1] - 1.0) and torch.allclose(y[:, 2], x[:, 2] - 2.0)  # x - min
    assert torch.allclose(norm.unnormalize("a", y)[:, 1:], x[:, 1:])
    # the default rules: no clamp, constant dims -> 0 (dim 1 is not constant for eps 1e-8)
    plain = MinMaxNormalize({"a": (lo, hi)})
    assert plain.normalize("a", x)[0, 0] == 19.0 and plain.normalize("a", x)[0, 2] == 0.0
    fresh = MinMaxNormalize()
    fresh.load_state_dict(norm.state_dict())
    assert fresh.clamp == 5.0 and fresh.constant == "offset"


def test_the_normaliser_is_named_for_what_it_does_and_the_old_name_still_works():
    """Issue 22.6: the transform maps bounds (min/max or mean -+ std) to [-1, 1]; ``MinMaxNormalize`` stays an alias."""
    from nowwam.data import BoundsNormalize, MinMaxNormalize as Old

    assert Old is BoundsNormalize and BoundsNormalize.__name__ == "BoundsNormalize"


def _state(**changes):
    good = MinMaxNormalize({"action": (torch.zeros(2), torch.ones(2))}).get_extra_state()
    return {**good, **changes}


@pytest.mark.parametrize("changes, match", [
    ({"keys": ["action", "observation.state"]}, "2 keys but 1 min and 1 max"),
    ({"low": [torch.zeros(2, 1)]}, "1-D"),
    ({"low": [torch.zeros(3)]}, "shapes"),
    ({"high": [torch.tensor([float("nan"), 1.0])]}, "NaN or inf"),
    ({"eps": "tiny"}, "eps"),
    ({"constant": "mean"}, "constant"),
    ({"clamp": -1.0}, "clamp"),
    ({"clip": "yes"}, "clip"),
    ({"keys": [3]}, "key"),
])
def test_a_stored_normaliser_state_goes_through_the_normalisers_checks(changes, match):
    """Issue 21.5: ``normalizer.json`` / a checkpoint's normaliser is checked like a fresh one, no silent truncation."""
    with pytest.raises(ValueError, match=match):
        MinMaxNormalize().set_extra_state(_state(**changes))


def test_a_stored_state_missing_a_field_names_it():
    state = _state()
    state.pop("eps")
    with pytest.raises(ValueError, match="'eps'"):
        MinMaxNormalize().set_extra_state(state)


def test_an_oversized_normalizer_json_is_refused_before_it_is_read(tmp_path):
    """Issue "Policies and runs as users keep and share them", item 5: a 600 MB normalizer.json was read whole."""
    from nowwam.data.normalize import NORMALIZER_JSON_MAX_BYTES, BoundsNormalize, read_normalizer_json

    norm = MinMaxNormalize({ACTION_KEY: (torch.zeros(2), torch.ones(2))})
    path = tmp_path / "normalizer.json"
    path.write_text(json.dumps(norm.to_json(), indent=2))
    assert BoundsNormalize.from_json(read_normalizer_json(path)).keys == norm.keys
    with open(path, "r+b") as f:  # sparse: 600 MB on record, nothing written
        f.truncate(600 << 20)
    with pytest.raises(ValueError, match=rf"normalizer.json is {600 << 20} bytes, more than the "
                                         rf"{NORMALIZER_JSON_MAX_BYTES} a normalizer.json may hold"):
        read_normalizer_json(path)
    path.write_bytes(b"\xff{")
    with pytest.raises(ValueError, match=r"normalizer.json is not JSON"):
        read_normalizer_json(path)
