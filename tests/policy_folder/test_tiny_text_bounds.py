"""The tiny random text encoder's options are bounded together, not only one by one (issue "Policies and runs as
users keep and share them", item 5: each ``tiny_text`` value was in 1..65536, and a 2 KB config asked for 34 GB)."""
from __future__ import annotations

import json

import pytest

from nowwam.modules.encoders import Qwen3TextEncoder
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy
from nowwam.policy_folder.import_authors import import_authors
from nowwam.policy_folder.spec import TINY_TEXT_MAX_BYTES, check_tiny_text, tiny_text_size
from tests.policy_folder.test_import_authors import SPEC, _arch, _their_state, _write

BIG = {"hidden_size": 8192, "num_layers": 32}  # each value allowed; together about 13 G parameters


def no_text_build(monkeypatch) -> None:
    """Make building the tiny text encoder fail: the size check must come first."""
    def refuse(*args, **kwargs):
        raise AssertionError("the tiny text encoder was built before its size was checked")

    monkeypatch.setattr(Qwen3TextEncoder, "tiny", classmethod(refuse))


def test_the_product_of_the_options_is_bounded_naming_them_and_the_estimate():
    params, size = tiny_text_size(BIG)
    assert params > 10**10 and size > TINY_TEXT_MAX_BYTES
    with pytest.raises(ValueError, match=r"encoders.tiny_text: hidden_size=8192, num_layers=32 ask for a tiny "
                                         r"text encoder of about 12\.9 G parameters \(51\.9 GB\), beyond the "
                                         r"bound of 1\.1 GB"):
        EncoderSpec.from_dict({**SPEC.to_dict(), "tiny_text": BIG})
    # a long context with many heads is the other product: one prompt's attention weights
    with pytest.raises(ValueError, match=r"num_heads=4096, max_length=65536 ask for"):
        check_tiny_text({"num_heads": 4096, "max_length": 65536})
    check_tiny_text({"hidden_size": 16, "head_dim": 8, "max_length": 48})  # the tutorials' size passes


def test_an_unknown_option_is_named():
    with pytest.raises(ValueError, match=r"encoders.tiny_text: unknown option\(s\) \['hidden'\]; known: "):
        EncoderSpec.from_dict({**SPEC.to_dict(), "tiny_text": {"hidden": 16}})


def test_a_policy_folder_asking_for_a_huge_tiny_encoder_is_refused_before_it_is_built(tmp_path, monkeypatch):
    src = _write(tmp_path / "theirs", _their_state())
    import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch())
    config = tmp_path / "ours" / "config.json"
    doc = json.loads(config.read_text())
    doc["encoders"]["tiny_text"] = BIG
    config.write_text(json.dumps(doc))  # a 2 KB edit
    no_text_build(monkeypatch)
    with pytest.raises(ValueError, match=r"ours/config.json: encoders.tiny_text: hidden_size=8192, num_layers=32 ask "
                                         r"for a tiny text encoder of about"):
        NowWAMPolicy.from_pretrained(tmp_path / "ours")


def test_a_spec_made_in_code_is_checked_when_built(monkeypatch):
    no_text_build(monkeypatch)
    with pytest.raises(ValueError, match=r"EncoderSpec.tiny_text: hidden_size=8192, num_layers=32 ask for"):
        EncoderSpec(tiny_text=BIG).build()
