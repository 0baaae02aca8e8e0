"""Camera pixels as the VAE sees them: two cameras resized and side by side, in ``[-1, 1]``.

NowWAM encodes the agent-view and the wrist camera as one image: each is
resized to ``224 x 224`` (bilinear, antialiased) and the two are placed side by
side (``224 x 448``), agent view on the left. The model's encoder
(:class:`~nowwam.modules.encoders.LatentEncoderModule`), the latent cache
(:func:`~nowwam.data.cache.frame_pixels`), the online augmentation and the
rollout viewer all build that image here, so train and eval pixels match.

A floor-0 module (torch and :mod:`nowwam.value_checks` only): the data pipeline
uses it without importing the model; :mod:`nowwam.modules.encoders.image`
re-exports both functions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from nowwam.value_checks import check_finite, value_checks_enabled

__all__ = ["concat_cameras", "to_signed_pixels", "resize_camera"]

def _check_image(name: str, image: Tensor) -> None:
    if not isinstance(image, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(image).__name__}.")
    if image.ndim < 3:
        raise ValueError(f"{name}: expected an image of shape [*B, 3, H, W], got shape {tuple(image.shape)}.")
    if image.shape[-3] != 3:
        raise ValueError(
            f"{name}: expected 3 colour channels at dim -3 (channels-first [*B, 3, H, W]), "
            f"got shape {tuple(image.shape)}."
        )
    if image.dtype != torch.uint8 and not torch.is_floating_point(image):
        raise TypeError(f"{name}: expected uint8 or a floating dtype in [0, 1], got {image.dtype}.")


def _to_unit_float(name: str, image: Tensor) -> Tensor:
    """``uint8 [0, 255]`` or float ``[0, 1]`` -> float ``[0, 1]`` (float32 for uint8)."""
    _check_image(name, image)
    if image.dtype == torch.uint8:
        return image.float().div_(255.0)
    if not value_checks_enabled():  # data-dependent: skipped inside compiled graphs
        return image
    check_finite(name, "image", image)
    if image.numel() and (image.min() < 0.0 or image.max() > 1.0):
        raise ValueError(
            f"{name}: floating images must lie in [0, 1], got range "
            f"[{image.min().item():.4g}, {image.max().item():.4g}]."
        )
    return image


def to_signed_pixels(image: Tensor, name: str = "image") -> Tensor:
    """Map a ``uint8`` (or float ``[0, 1]``) image to float ``[-1, 1]``, no resizing.

    Args:
        image: ``[*B, 3, H, W]``, ``uint8`` or floating in ``[0, 1]``.
        name: how errors refer to the input.

    Examples:
        >>> import torch
        >>> img = torch.zeros(3, 1, 2, dtype=torch.uint8)
        >>> img[..., 1] = 255
        >>> to_signed_pixels(img)[0]
        tensor([[-1.,  1.]])
    """
    return _to_unit_float(name, image) * 2.0 - 1.0


def _resize(image: Tensor, size: int) -> Tensor:
    if image.shape[-2:] == (size, size):
        return image
    batch = image.shape[:-3]
    flat = image.reshape(-1, *image.shape[-3:])
    if flat.shape[0] == 0:
        return image.new_empty(*batch, 3, size, size)
    # Antialiasing matters: LIBERO frames are 256 (or 512) and go down to 224.
    out = F.interpolate(flat, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return out.reshape(*batch, *out.shape[-3:])


def resize_camera(image: Tensor, size: int, name: str = "image") -> Tensor:
    """One camera ``[*B, 3, H, W]`` (``uint8`` or float ``[0, 1]``) as float ``[0, 1]`` at ``size x size``.

    The same antialiased bilinear resize as :func:`concat_cameras`, so
    augmenting after this resize and then concatenating resizes only once.

    Examples:
        >>> import torch
        >>> resize_camera(torch.full((2, 3, 64, 64), 255, dtype=torch.uint8), 16).unique().tolist()
        [1.0]
    """
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"resize_camera: size must be a positive int, got {size!r}.")
    return _resize(_to_unit_float(name, image), size).clamp_(0.0, 1.0)


def concat_cameras(agent: Tensor, wrist: Tensor, size: int = 224) -> Tensor:
    """Resize both cameras to ``size x size`` and put them side by side.

    Args:
        agent: agent-view camera ``[*B, 3, H, W]``, ``uint8`` or float in ``[0, 1]``.
        wrist: wrist camera ``[*B, 3, H', W']`` with the same batch dims and
            value convention (its resolution may differ).
        size: side of each resized camera. Defaults to 224.

    Returns:
        Float ``[*B, 3, size, 2 * size]`` in ``[-1, 1]``, agent view on the
        left (float32 for ``uint8`` inputs, else the input dtype).

    Raises:
        ValueError: wrong rank / channels, mismatched batch dims, floats out of
            ``[0, 1]`` or non-finite, ``size < 1``.
        TypeError: non-tensor input or a dtype that is neither ``uint8`` nor float.

    Examples:
        >>> import torch
        >>> agent = torch.full((2, 3, 256, 256), 255, dtype=torch.uint8)
        >>> wrist = torch.zeros(2, 3, 128, 128, dtype=torch.uint8)
        >>> x = concat_cameras(agent, wrist, size=32)
        >>> x.shape, x.dtype
        (torch.Size([2, 3, 32, 64]), torch.float32)
        >>> x[..., :32].unique().tolist(), x[..., 32:].unique().tolist()
        ([1.0], [-1.0])
    """
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"concat_cameras: size must be a positive int, got {size!r}.")
    agent_f = _to_unit_float("concat_cameras(agent)", agent)
    wrist_f = _to_unit_float("concat_cameras(wrist)", wrist)
    if agent.shape[:-3] != wrist.shape[:-3]:
        raise ValueError(
            f"concat_cameras: agent and wrist batch dims differ: {tuple(agent.shape)} vs {tuple(wrist.shape)}."
        )
    if agent_f.dtype != wrist_f.dtype:
        wrist_f = wrist_f.to(agent_f.dtype)
    both = torch.cat([_resize(agent_f, size), _resize(wrist_f, size)], dim=-1)
    # Clamp: the antialiasing filter is non-negative, so this only removes float round-off.
    return (both * 2.0 - 1.0).clamp_(-1.0, 1.0)
