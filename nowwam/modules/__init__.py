"""TensorDict-ready building blocks: noiser, backbones, action expert, policy."""
from nowwam.modules.action_expert import ActionExpert, ActionExpertConfig, mixed_attention
from nowwam.modules.action_heads import ActionHead, FlowMatchingHead, RegressionHead, make_action_head
from nowwam.modules.backbones import BACKBONES, Flux2Backbone, GenerativeBackbone, make_backbone
from nowwam.modules.model import NowWAM
from nowwam.modules.noiser import FlowNoiser

__all__ = [
    "ActionExpert",
    "ActionExpertConfig",
    "ActionHead",
    "BACKBONES",
    "FlowMatchingHead",
    "FlowNoiser",
    "Flux2Backbone",
    "GenerativeBackbone",
    "NowWAM",
    "RegressionHead",
    "make_action_head",
    "make_backbone",
    "mixed_attention",
]
