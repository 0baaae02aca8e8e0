"""The Qwen3 text encoder's weight dtype is explicit, not the installed transformers' default.

transformers 4.x loads a checkpoint in fp32 unless told otherwise; transformers
5 loads it in the checkpoint's own dtype (``dtype="auto"``). The authors load
Qwen with ``torch_dtype=torch.bfloat16`` (``nowwam/policy.py`` of
github.com/xmz111/NowWAM); here the dtype is always passed.
"""
from __future__ import annotations

import pytest
import torch

from nowwam.modules.encoders import Qwen3TextEncoder
from nowwam.modules.encoders.text import dtype_load_kwarg


@pytest.fixture
def bf16_checkpoint(tmp_path):
    enc = Qwen3TextEncoder.tiny(max_length=16)
    enc.model.to(torch.bfloat16).save_pretrained(tmp_path / "text_encoder")
    enc.tokenizer.save_pretrained(tmp_path / "tokenizer")
    return tmp_path


def test_default_dtype_is_fp32_whatever_the_checkpoint(bf16_checkpoint):
    loaded = Qwen3TextEncoder.from_pretrained(bf16_checkpoint, max_length=16, hidden_layers=(1, 2, 3))
    assert loaded.dtype == torch.float32
    assert loaded.encode(["open the drawer"])[0].dtype == torch.float32


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_explicit_dtype(bf16_checkpoint, dtype):
    loaded = Qwen3TextEncoder.from_pretrained(bf16_checkpoint, dtype=dtype, max_length=16, hidden_layers=(1, 2, 3))
    assert loaded.dtype == dtype and loaded.encode(["open the drawer"])[0].dtype == dtype


def test_dtype_keyword_follows_transformers_version():
    assert dtype_load_kwarg(torch.bfloat16, "5.0.0") == {"dtype": torch.bfloat16}
    assert dtype_load_kwarg(torch.bfloat16, "4.55.2") == {"torch_dtype": torch.bfloat16}
    assert dtype_load_kwarg(torch.float32, "4.56.0") == {"dtype": torch.float32}
