"""An imported checkpoint is scored the authors' way by default (issue "One benchmark, one score", item 3): its
encoders load in bf16 and its config.json's ``eval`` section holds their evaluation, the ``libero_authors`` preset's."""
from __future__ import annotations

import json

import pytest
import torch

from nowwam.keys import ACTION_CHUNK_KEY
from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
from nowwam.policy_folder import NowWAMPolicy
from nowwam.policy_folder.import_authors import import_authors
from nowwam.training.config import PRESETS
from tests.policy_folder.test_import_authors import SPEC, _arch, _their_state, _write
from tests.policy_folder.test_import_authors_encoders import _obs


def _encoder_dtypes(policy: NowWAMPolicy) -> set[torch.dtype]:
    parts = [m.encoder for m in policy.module if isinstance(m, (LatentEncoderModule, TextEncoderModule))]
    return {p.dtype for part in parts for p in part.parameters()}


def test_an_imported_folder_holds_the_authors_evaluation_and_bf16_encoders(tmp_path):
    assert SPEC.dtype == "fp32"  # the caller's spec says nothing: the authors' dtype is the default
    import_authors(_write(tmp_path / "theirs", _their_state()), tmp_path / "ours", encoders=SPEC, backbone_config=_arch())
    doc = json.loads((tmp_path / "ours" / "config.json").read_text())
    config = doc["config"]  # the run config a policy folder records, read by python -m nowwam.eval --policy
    authors = PRESETS["libero_authors"]().eval
    assert config["eval"] == {"protocol": authors.protocol, "liberoplus_rollout": authors.liberoplus_rollout,
                              "precision": authors.precision, "liberoplus_task_string": authors.liberoplus_task_string,
                              "chunk_execute": 12}
    assert (config["eval"]["protocol"], config["eval"]["precision"]) == ("long", "bf16_fp32_residual")
    assert config["data"]["encoder_dtype"] == "bf16" == PRESETS["libero_authors"]().data.encoder_dtype
    assert doc["encoders"]["dtype"] == "bf16"
    loaded = NowWAMPolicy.from_pretrained(tmp_path / "ours")
    assert _encoder_dtypes(loaded) == {torch.bfloat16}
    assert loaded(_obs())[ACTION_CHUNK_KEY].shape == (1, 16, 7)  # and it acts


def test_encoder_dtype_none_keeps_the_spec_and_a_bad_one_is_named(tmp_path):
    src = _write(tmp_path / "theirs", _their_state())
    import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch(), encoder_dtype=None)
    assert _encoder_dtypes(NowWAMPolicy.from_pretrained(tmp_path / "ours")) == {torch.float32}
    with pytest.raises(ValueError, match=r"encoder_dtype must be one of \['bf16', 'fp32'\] or None, got 'fp16'"):
        import_authors(src, tmp_path / "other", encoders=SPEC, backbone_config=_arch(), encoder_dtype="fp16")
