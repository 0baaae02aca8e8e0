"""train_libero.py builds the frozen encoders in the preset's dtype: bf16 in the authors' presets, fp32 otherwise."""
import sys

import pytest


@pytest.fixture(scope="module")
def tutorial(train_libero):
    return train_libero


@pytest.mark.parametrize("preset,dtype", [("cpu_default", "fp32"), ("libero_authors", "bf16"),
                                          ("libero_zimage_authors", "bf16"), ("robocasa_authors", "bf16")])
def test_encoder_dtype_from_the_preset(tutorial, monkeypatch, preset, dtype):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--preset", preset])
    args, overrides = tutorial.parse_args()
    cfg = tutorial.make_config(args, overrides)
    assert cfg.data.encoder_dtype == dtype
    spec = tutorial.encoder_spec(args, cfg.model.backbone, cfg.data.chat_template, None, cfg.data.encoder_dtype)
    assert spec.dtype == dtype


def test_encoder_dtype_can_be_overridden(tutorial, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--preset", "libero_authors", "data.encoder_dtype=fp32"])
    args, overrides = tutorial.parse_args()
    assert tutorial.make_config(args, overrides).data.encoder_dtype == "fp32"
