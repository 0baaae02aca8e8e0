"""Generative backbones behind one interface (see :mod:`nowwam.modules.backbones.base`)."""
from __future__ import annotations

from nowwam.modules.backbones.base import BackboneOutput, GenerativeBackbone, insert_state_token
from nowwam.modules.backbones.flux2 import Flux2Backbone, prune_flux2
from nowwam.modules.backbones.recording import KVRecorder, LayerRecord
from nowwam.modules.backbones.zimage import ZImageBackbone, prune_zimage

__all__ = [
    "BackboneOutput",
    "GenerativeBackbone",
    "Flux2Backbone",
    "KVRecorder",
    "LayerRecord",
    "BACKBONES",
    "backbone_class",
    "make_backbone",
    "insert_state_token",
    "prune_flux2",
    "ZImageBackbone",
    "prune_zimage",
]

#: name -> backbone class; a new backbone registers itself here.
BACKBONES: dict[str, type[GenerativeBackbone]] = {"flux2": Flux2Backbone, "zimage": ZImageBackbone}


def backbone_class(name: str) -> type[GenerativeBackbone]:
    """The registered backbone class of family ``name``; an unknown family is refused by name.

    Everything that differs per family (tiny config keyword, pruning keywords, RoPE layouts, VAE class,
    chat template) is read from this class, so a new family is its class plus its entry in :data:`BACKBONES`.

    Examples:
        >>> backbone_class("zimage").tiny_text_dim_kwarg
        'cap_feat_dim'
    """
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; available: {sorted(BACKBONES)}.")
    return BACKBONES[name]


def make_backbone(name: str, pretrained: str | None = None, **kwargs) -> GenerativeBackbone:
    """Build a backbone by family name: tiny random when ``pretrained`` is None.

    Examples:
        >>> make_backbone("flux2").family, make_backbone("zimage").family
        ('flux2', 'zimage')
    """
    cls = backbone_class(name)
    if pretrained is None:
        return cls.tiny(**kwargs)
    return cls.from_pretrained(pretrained, **kwargs)
