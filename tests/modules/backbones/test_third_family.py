"""A third backbone family is its class plus its BACKBONES entry: no branch elsewhere names a family."""
import pytest
import torch

from nowwam.modules import NowWAM
from nowwam.modules.backbones import BACKBONES, Flux2Backbone, backbone_class
from nowwam.modules.encoders import Flux2LatentEncoder
from nowwam.policy_folder.spec import EncoderSpec


class ToyLatentEncoder(Flux2LatentEncoder):
    """The toy family's own VAE encoder class (FLUX.2's latent layout, another class)."""


class ToyBackbone(Flux2Backbone):
    """A toy family: FLUX.2's transformer under another name, with its own per-family settings."""

    family = "toy"
    chat_template_thinking = True
    rope_slot_layouts = ("sequence",)

    @classmethod
    def rope_slot_kwargs(cls, rope_slots):
        return super(Flux2Backbone, cls).rope_slot_kwargs(rope_slots)  # the base rule: 'sequence' only

    @classmethod
    def latent_encoder_class(cls):
        return ToyLatentEncoder


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(BACKBONES, "toy", ToyBackbone)  # restored after the test
    return ToyBackbone


def test_a_registered_third_family_builds_a_model_from_its_config(toy):
    model = NowWAM.from_config({"backbone": "toy", "chunk_size": 4}, text_dim=24)
    assert type(model.backbone) is ToyBackbone and model.backbone.text_dim == 24
    latent, text = torch.randn(1, model.backbone.latent_channels, 2, 4), torch.randn(1, 5, 24)
    assert model.act(latent, text, torch.ones(1, 5, dtype=torch.bool), torch.randn(1, 8)).shape == (1, 4, 7)
    with pytest.raises(ValueError, match="rope_slots='edit_reference' is not defined for 'toy'"):
        NowWAM.from_config({"backbone": "toy", "rope_slots": "edit_reference"})


def test_the_encoder_spec_builds_the_familys_own_vae_and_chat_template(toy):
    image, text = EncoderSpec(backbone="toy", image_size=32, text_hidden_layers=(-1,), tiny_text={"hidden_size": 16, "head_dim": 8}).build()
    assert type(image) is ToyLatentEncoder
    assert text.chat_template_kwargs == {"enable_thinking": True}


def test_an_unknown_family_is_refused_by_name_not_given_the_zimage_vae():
    assert "nope" not in BACKBONES
    with pytest.raises(ValueError, match="unknown backbone 'nope'"):
        EncoderSpec(backbone="nope", image_size=32).build()
    with pytest.raises(ValueError, match="unknown backbone 'nope'"):
        NowWAM.from_config({"backbone": "nope"})
    assert backbone_class("flux2") is Flux2Backbone
