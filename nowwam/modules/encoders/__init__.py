"""Observation encoders: camera images -> VAE latents, instructions -> Qwen3 text tokens.

Examples:
    >>> from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder
    >>> Flux2LatentEncoder.tiny().latent_shape(224, 448)
    (128, 14, 28)
    >>> Qwen3TextEncoder.tiny(max_length=32).encode(["open the drawer"])[0].shape
    torch.Size([1, 32, 96])
"""
from nowwam.modules.encoders.image import (
    Flux2LatentEncoder,
    LatentEncoderModule,
    ZImageLatentEncoder,
    concat_cameras,
    to_signed_pixels,
)
from nowwam.modules.encoders.text import (
    DEFAULT_PROMPT_TEMPLATE,
    FLUX2_HIDDEN_LAYERS,
    ZIMAGE_HIDDEN_LAYERS,
    Qwen3TextEncoder,
    TextEncoderModule,
    build_tiny_tokenizer,
)

__all__ = [
    "concat_cameras",
    "to_signed_pixels",
    "Flux2LatentEncoder",
    "ZImageLatentEncoder",
    "LatentEncoderModule",
    "DEFAULT_PROMPT_TEMPLATE",
    "FLUX2_HIDDEN_LAYERS",
    "ZIMAGE_HIDDEN_LAYERS",
    "Qwen3TextEncoder",
    "TextEncoderModule",
    "build_tiny_tokenizer",
]
