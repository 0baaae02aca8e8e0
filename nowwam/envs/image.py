"""Image-side TorchRL transforms (resize, side-by-side concatenation).

torchvision does not import beside the pinned torch, so resizing is plain
:func:`torch.nn.functional.interpolate`.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs.transforms import Transform

from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

__all__ = ["ResizeImages", "SideBySideImages", "resize_uint8"]


def resize_uint8(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear, antialiased resize of ``uint8 [..., C, H, W]`` images.

    Examples:
        >>> resize_uint8(torch.full((3, 256, 256), 7, dtype=torch.uint8), (224, 224)).unique()
        tensor([7], dtype=torch.uint8)
    """
    if image.dtype != torch.uint8:
        raise TypeError(f"expected uint8 images, got {image.dtype}")
    if image.ndim < 3:
        raise ValueError(f"expected [..., C, H, W] images, got shape {tuple(image.shape)}")
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    lead = image.shape[:-3]
    flat = image.reshape(-1, *image.shape[-3:]).float()
    out = F.interpolate(flat, size=size, mode="bilinear", antialias=True, align_corners=False)
    return out.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, image.shape[-3], *size)


class ResizeImages(Transform):
    """Resize ``uint8 [C, H, W]`` camera entries to ``size``.

    Args:
        size: target ``(H, W)`` or a single int for square images.
        in_keys: image entries. Defaults to agent-view and wrist images.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"image": torch.zeros(3, 64, 64, dtype=torch.uint8)}})
        >>> ResizeImages(32, in_keys=[("observation", "image")])._call(td)["observation", "image"].shape
        torch.Size([3, 32, 32])
    """

    def __init__(self, size: int | Sequence[int], in_keys: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY)):
        size = (int(size), int(size)) if isinstance(size, int) else tuple(int(s) for s in size)
        if len(size) != 2 or min(size) < 1:
            raise ValueError(f"size must be a positive int or (H, W), got {size}")
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.size = size

    def _apply_transform(self, image: torch.Tensor) -> torch.Tensor:
        return resize_uint8(image, self.size)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key not in observation_spec.keys(True, True):
                continue
            spec = observation_spec[key]
            observation_spec[key] = Unbounded(
                shape=(*spec.shape[:-2], *self.size), dtype=spec.dtype, device=spec.device
            )
        return observation_spec


class SideBySideImages(Transform):
    """Concatenate two ``[C, H, W]`` cameras along width: ``[C, H, 2W]``.

    The NowWAM backbone sees agent-view and wrist images side by side
    (224 x 448 -> 14 x 28 latent tokens).

    Args:
        left: left image key. Defaults to the agent-view image.
        right: right image key. Defaults to the wrist image.
        out_key: output key. Defaults to ``("observation", "image_pair")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"image": torch.zeros(3, 8, 8, dtype=torch.uint8),
        ...                                  "wrist_image": torch.ones(3, 8, 8, dtype=torch.uint8)}})
        >>> SideBySideImages()._call(td)["observation", "image_pair"].shape
        torch.Size([3, 8, 16])
    """

    def __init__(
        self,
        left: NestedKey = IMAGE_KEY,
        right: NestedKey = WRIST_IMAGE_KEY,
        out_key: NestedKey = ("observation", "image_pair"),
    ):
        super().__init__(in_keys=[left, right], out_keys=[out_key])

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        left, right = (tensordict.get(k) for k in self.in_keys)
        if left.shape[:-1] != right.shape[:-1]:
            raise ValueError(
                f"cannot put {self.in_keys[0]} {tuple(left.shape)} beside {self.in_keys[1]} {tuple(right.shape)}: "
                "leading dims and height must match"
            )
        tensordict.set(self.out_keys[0], torch.cat([left, right], -1))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        left, right = (observation_spec[k] for k in self.in_keys)
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*left.shape[:-1], left.shape[-1] + right.shape[-1]), dtype=left.dtype, device=left.device
        )
        return observation_spec
