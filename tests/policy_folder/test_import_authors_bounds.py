"""Sizes in an authors' checkpoint folder are checked before anything is allocated from them.

Issue "Policies and runs as users keep and share them", item 5: ``action_hidden_dim: 1000000`` in their
``config.json`` asked for 4 TB before failing.
"""
from __future__ import annotations

import pytest
import torch

from nowwam.modules.model import NowWAM
from nowwam.policy_folder.import_authors import AUTHORS_JSON_MAX_BYTES, import_authors
from tests.policy_folder.test_import_authors import CONFIG, SPEC, _arch, _their_state, _write


@pytest.fixture
def no_real_build(monkeypatch):
    """Refuse any NowWAM built off the meta device: what the import checks must come before."""
    init = NowWAM.__init__

    def guarded(self, *args, **kwargs):
        if torch.get_default_device().type != "meta":
            raise AssertionError("a real model was built before the sizes were checked")
        init(self, *args, **kwargs)

    monkeypatch.setattr(NowWAM, "__init__", guarded)


@pytest.mark.parametrize("field, value, message", [
    ("action_hidden_dim", 1_000_000, r"action_hidden_dim=1000000 must be an int in 1\.\.16384"),
    ("double_blocks", 100_000, r"double_blocks=100000 must be an int in 1\.\.1024"),
    ("proprio_dim", "8", r"proprio_dim='8' must be an int"),
    ("action_horizon", 10**9, r"action_horizon=1000000000 must be an int in 1\.\.4096"),
])
def test_sizes_in_their_config_are_refused_by_their_name_before_anything_is_built(tmp_path, no_real_build, field,
                                                                                   value, message):
    src = _write(tmp_path / "theirs", _their_state(), config={**CONFIG, field: value})
    with pytest.raises(ValueError, match=rf"theirs/config.json: {message}"):
        import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch())
    assert not (tmp_path / "ours").exists()


def test_a_config_that_does_not_fit_model_pth_is_refused_before_the_real_model_is_built(tmp_path, no_real_build):
    # within every bound, but not the model model.pth holds: found on the meta device
    src = _write(tmp_path / "theirs", _their_state(), config={**CONFIG, "action_hidden_dim": 4096})
    with pytest.raises(ValueError, match=r"model.pth: mixtures.action.action_encoder.weight has shape \(16, 7\), "
                                         r"our expert.action_in.weight is \(4096, 7\)"):
        import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch())


def test_the_transformer_config_given_is_bounded_too(tmp_path, no_real_build):
    src = _write(tmp_path / "theirs", _their_state())
    with pytest.raises(ValueError, match=r"with the transformer config given: backbone.config.attention_head_dim="
                                         r"1000000 is beyond the bound"):
        import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config={**_arch(), "attention_head_dim": 10**6})


@pytest.mark.parametrize("name", ["config.json", "dataset_stats.json"])
def test_an_oversized_json_file_is_refused_before_it_is_read(tmp_path, name):
    src = _write(tmp_path / "theirs", _their_state())
    with open(src / name, "r+b") as f:  # sparse: the size is on record, nothing is written
        f.truncate(AUTHORS_JSON_MAX_BYTES + 1)
    with pytest.raises(ValueError, match=rf"theirs/{name} is {AUTHORS_JSON_MAX_BYTES + 1} bytes, more than the "
                                         rf"{AUTHORS_JSON_MAX_BYTES}"):
        import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch())
