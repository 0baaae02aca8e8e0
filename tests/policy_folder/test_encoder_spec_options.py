"""EncoderSpec options: dtype (without making runs stored before it un-resumable) and the chat template."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from nowwam.policy_folder import EncoderSpec, policy_document
from nowwam.training.resume_state import plain
from nowwam.training.trainer import ResumeConfigError
from tests.training.toy_run import make_trainer

TINY = {"hidden_size": 16, "head_dim": 8, "max_length": 8}


def spec(**kw) -> EncoderSpec:
    return EncoderSpec(image_size=32, tiny_text=TINY, text_hidden_layers=(1, 2, 3), **kw)


def old_identity() -> dict:
    """What a run stored as ``asdict(spec)`` before the dtype field existed."""
    stored = dataclasses.asdict(spec())
    del stored["dtype"]
    return plain(stored)


def test_default_spec_stores_what_old_runs_stored():
    assert plain(spec().to_dict()) == old_identity()
    assert EncoderSpec.from_dict(old_identity()) == spec()  # an old document reads as fp32
    assert spec(dtype="bf16").to_dict()["dtype"] == "bf16"
    assert EncoderSpec.from_dict(spec(dtype="bf16").to_dict()) == spec(dtype="bf16")
    doc = policy_document({"model": {}, "data": {}}, spec())
    assert "dtype" not in doc["encoders"]


def test_resume_of_an_old_identity(tmp_path):
    first = make_trainer(str(tmp_path), steps=2, ckpt_every=2)
    first.data_identity = {"dataset": "abc", "encoders": old_identity()}
    first.train()
    same = make_trainer(str(tmp_path), steps=3, ckpt_every=3)
    same.data_identity = {"dataset": "abc", "encoders": spec().to_dict()}
    with pytest.warns(RuntimeWarning, match="train.steps"):
        assert [m["step"] for m in same.train()] == [3]
    other = make_trainer(str(tmp_path), steps=4, ckpt_every=2)
    other.data_identity = {"dataset": "abc", "encoders": spec(dtype="bf16").to_dict()}
    with pytest.raises(ResumeConfigError, match="'dtype': 'bf16'"):
        other.train()


@pytest.mark.parametrize("name,dtype", [("fp32", torch.float32), ("bf16", torch.bfloat16)])
def test_build_uses_the_dtype(name, dtype):
    image, text = spec(dtype=name).build()
    assert image.dtype == dtype and text.dtype == dtype
    embeds, _ = text.encode(["open the drawer"])
    latent = image.encode(torch.zeros(1, 3, 32, 32))
    assert embeds.dtype == dtype and latent.dtype == dtype and torch.isfinite(latent.float()).all()


def test_bad_dtype_named():
    with pytest.raises(ValueError, match=r"encoders.dtype must be one of \['bf16', 'fp32'\], got 'fp16'"):
        EncoderSpec.from_dict({**spec().to_dict(), "dtype": "fp16"})


@pytest.mark.parametrize("backbone,thinking", [("flux2", False), ("zimage", True)])
def test_chat_template_thinking_follows_the_backbones_pipeline(backbone, thinking):
    # FLUX.2-klein's pipeline renders with enable_thinking=False, diffusers' ZImagePipeline with True
    _, text = EncoderSpec(backbone=backbone, image_size=32, tiny_text=TINY, text_hidden_layers=(1, 2, 3),
                          use_chat_template=True).build()
    assert text.chat_template_kwargs == {"enable_thinking": thinking}
