"""The authors' RoboCasa image augmentation (github xmz111/NowWAM, ``training/robocasa_data.py``, ``augment_image``).

Unlike the LIBERO recipe (:class:`~nowwam.data.ImageAugment`: a per-sample
coin, noise, rotation, at 224 px), every RoboCasa training frame is:

1. cropped to a window of ``int(0.95 H) x int(0.95 W)`` of the *stored* ego
   view (168 x 256 in their data) at a uniformly drawn integer offset, and
   squashed (aspect not kept) to ``size x size`` (224) with a bilinear resize;
2. colour-jittered in a random order of brightness ``U(0.7, 1.3)``, contrast
   ``U(0.6, 1.4)``, saturation ``U(0.5, 1.5)`` and hue ``U(-0.08, 0.08)``.

No gamma, exposure, noise or rotation, and no coin: always. The jitter uses
the same primitives as the LIBERO recipe (:mod:`nowwam.data.augment_ops`);
their PIL ops round to 8 bits between steps, these do not.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.batch_slice import draw_global
from nowwam.data import augment_ops as ops
from nowwam.data.generator_state import GeneratorState
from nowwam.keys import IMAGE_KEY

__all__ = ["RoboCasaAugment", "RoboCasaDraws", "AUGMENT_RECIPES"]

#: ``data.augment_recipe`` values: which augmentation ``data.augment`` applies
AUGMENT_RECIPES = ("libero", "robocasa")
_JITTER = ("brightness", "contrast", "saturation", "hue")


@dataclass
class RoboCasaDraws:
    """Random parameters of ``n`` frames (``[n]`` CPU tensors; ``order`` ``[n, 4]``)."""

    top: torch.Tensor
    left: torch.Tensor
    order: torch.Tensor
    brightness: torch.Tensor
    contrast: torch.Tensor
    saturation: torch.Tensor
    hue: torch.Tensor


class RoboCasaAugment(GeneratorState, Transform):
    """Crop 95 %, squash to ``size``, jitter: the authors' RoboCasa augmentation (module docstring).

    Args:
        in_keys: image keys ``[*B, 3, H, W]`` (``uint8`` or float ``[0, 1]``);
            written back as float ``[*B, 3, size, size]`` in ``[0, 1]``.
        size: output side. Defaults to 224.
        crop: window side fraction. Defaults to 0.95.
        brightness / contrast / saturation: jitter strengths ``x``: factors ``U(1 - x, 1 + x)``.
        hue: hue shift ``U(-x, x)`` of a full turn.
        generator: CPU ``torch.Generator`` for reproducible draws.

    Examples:
        >>> from tensordict import TensorDict
        >>> aug = RoboCasaAugment(in_keys=["img"], generator=torch.Generator().manual_seed(0))
        >>> td = TensorDict({"img": torch.randint(0, 256, (2, 3, 168, 256), dtype=torch.uint8)}, [2])
        >>> aug(td)["img"].shape
        torch.Size([2, 3, 224, 224])
    """

    def __init__(self, in_keys: Sequence[NestedKey] = (IMAGE_KEY,), *, size: int = 224, crop: float = 0.95,
                 brightness: float = 0.3, contrast: float = 0.4, saturation: float = 0.5, hue: float = 0.08,
                 generator: torch.Generator | None = None) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        if not 0.0 < crop <= 1.0:
            raise ValueError(f"RoboCasaAugment: crop must lie in (0, 1], got {crop}.")
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0.0 <= v < 1.0:
                raise ValueError(f"RoboCasaAugment: {name} must lie in [0, 1), got {v}.")
        if not 0.0 <= hue <= 0.5:
            raise ValueError(f"RoboCasaAugment: hue must lie in [0, 0.5], got {hue}.")
        self.size, self.crop = int(size), float(crop)
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, hue
        self.generator = generator

    def fingerprint(self) -> str:
        """A string naming every parameter (part of augmented-cache keys)."""
        return (f"robocasa-aug(size={self.size},crop={self.crop},b={self.brightness},c={self.contrast},"
                f"s={self.saturation},h={self.hue})")


    def _u(self, n: int, low: float, high: float) -> torch.Tensor:
        return draw_global(lambda k: low + (high - low) * torch.rand(k, generator=self.generator), n)

    def draw(self, n: int, height: int, width: int) -> RoboCasaDraws:
        """All random parameters of ``n`` frames of ``height x width``."""
        h, w = int(height * self.crop), int(width * self.crop)
        return RoboCasaDraws(
            top=draw_global(lambda k: torch.randint(0, height - h + 1, (k,), generator=self.generator), n),
            left=draw_global(lambda k: torch.randint(0, width - w + 1, (k,), generator=self.generator), n),
            order=draw_global(lambda k: torch.argsort(torch.rand(k, len(_JITTER), generator=self.generator), dim=1), n),
            brightness=self._u(n, 1 - self.brightness, 1 + self.brightness),
            contrast=self._u(n, 1 - self.contrast, 1 + self.contrast),
            saturation=self._u(n, 1 - self.saturation, 1 + self.saturation),
            hue=self._u(n, -self.hue, self.hue),
        )

    def augment(self, images: torch.Tensor) -> torch.Tensor:
        """``[*B, 3, H, W]`` (uint8 or float ``[0, 1]``) -> float ``[*B, 3, size, size]`` in ``[0, 1]``."""
        if images.ndim < 3 or images.shape[-3] != 3:
            raise ValueError(f"RoboCasaAugment: images must be [*B, 3, H, W], got shape {tuple(images.shape)}.")
        if images.dtype != torch.uint8 and not torch.is_floating_point(images):
            raise TypeError(f"RoboCasaAugment: images must be uint8 or float, got {images.dtype}.")
        batch, (height, width) = images.shape[:-3], images.shape[-2:]
        flat = images.reshape(-1, 3, height, width)
        x = flat.float() / 255.0 if images.dtype == torch.uint8 else flat.float()
        d = self.draw(x.shape[0], height, width)
        h, w = int(height * self.crop), int(width * self.crop)
        crops = torch.stack([x[i, :, t:t + h, l:l + w] for i, (t, l) in enumerate(zip(d.top.tolist(), d.left.tolist()))]) \
            if x.shape[0] else x.new_empty(0, 3, h, w)
        y = F.interpolate(crops, size=(self.size, self.size), mode="bilinear", align_corners=False,
                          antialias=True).clamp(0, 1)
        fns = {"brightness": ops.adjust_brightness, "contrast": ops.adjust_contrast,
               "saturation": ops.adjust_saturation, "hue": ops.adjust_hue}
        for k in range(len(_JITTER)):  # each frame applies the op its own permutation puts at position k
            for j, name in enumerate(_JITTER):
                rows = (d.order[:, k] == j).nonzero().flatten()
                if rows.numel() and not (name == "hue" and self.hue == 0):
                    y[rows.to(y.device)] = fns[name](y[rows.to(y.device)], getattr(d, name)[rows])
        return y.reshape(*batch, 3, self.size, self.size)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"RoboCasaAugment: missing image key {key!r}.")
            tensordict.set(key, self.augment(value.as_subclass(torch.Tensor)))
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
