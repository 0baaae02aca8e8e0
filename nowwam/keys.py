"""Canonical TensorDict keys used across nowwam.

Observation, instruction and action keys are re-exported from
:mod:`torchrl.data.vla` so that nowwam modules speak the same schema as TorchRL's
VLA envs, datasets and :class:`~torchrl.modules.MultiStepActorWrapper`. The keys
below that are *not* in TorchRL are nowwam's own additions; every module still
takes its keys as constructor arguments or through ``set_keys``, these are only
the shared defaults.
"""
from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
)

__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "ACTION_DIM_MASK_KEY",
    "STATE_DIM_MASK_KEY",
    "IMAGE_KEY",
    "WRIST_IMAGE_KEY",
    "INSTRUCTION_KEY",
    "OBSERVATION_KEY",
    "STATE_KEY",
    "LATENT_KEY",
    "TARGET_LATENT_KEY",
    "TEXT_EMBEDS_KEY",
    "TEXT_MASK_KEY",
    "NOISER_NAMESPACE",
]

#: Wrist camera image ``uint8 [*B, 3, H, W]`` (the LeRobot LIBERO ``wrist_image``).
WRIST_IMAGE_KEY: NestedKey = ("observation", "wrist_image")
#: Clean latent of the current (two-camera) observation in the backbone's native
#: layout, e.g. ``[*B, 128, 14, 28]`` for FLUX.2 after 2x2 patchification.
LATENT_KEY: NestedKey = ("observation", "latent")
#: Latent of a separate visual target (future / past frame) for the
#: ImageWAM-style ablations. Same layout as :data:`LATENT_KEY`.
TARGET_LATENT_KEY: NestedKey = ("visual_target", "latent")
#: Cached text-encoder output ``float [*B, L, D_text]``.
TEXT_EMBEDS_KEY: NestedKey = ("observation", "text_embeds")
#: Valid-token mask for :data:`TEXT_EMBEDS_KEY`, ``bool [*B, L]`` (True = real token).
TEXT_MASK_KEY: NestedKey = ("observation", "text_mask")
#: Per-dimension validity of the action vector, ``bool [*B, action_dim]``.
ACTION_DIM_MASK_KEY: NestedKey = "action_dim_is_valid"
#: Per-dimension validity of the proprio state, ``bool [*B, state_dim]`` (``pad_state_dim``: datasets of
#: several embodiments padded to one state size).
STATE_DIM_MASK_KEY: NestedKey = "state_dim_is_valid"
#: Default namespace of :class:`~nowwam.modules.FlowNoiser` outputs.
NOISER_NAMESPACE: str = "noiser"
