"""Frames stored at the size they are trained at.

Converting at the source resolution stores every frame decoded and
uncompressed: the authors' four LIBERO suites (two 512 x 512 cameras, ~300 k
frames) would take ~440 GiB. The readers instead take an ``image_size`` and
resize each camera frame once, while converting, with *exactly* the
resampling of the evaluation environments
(:func:`nowwam.envs.image.resize_uint8`: bilinear, antialiased, rounded back
to ``uint8``), so a frame the model trains on and a frame the simulator hands
it at evaluation go through the same arithmetic. (This module keeps its own
copy because the data floor may not import ``nowwam.envs``;
``tests/data/test_frame_size.py`` checks the two agree bit for bit.)

:func:`stored_frame_size` picks the size a run stores: the run's image size,
except for recipes that augment the raw frames before the VAE (the authors'
LIBERO recipe crops and rotates 256 x 256 frames, then resizes to 224), which
store the 256 x 256 frames when the run's size is the authors' 224.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = ["resize_frames", "stored_frame_size", "frame_size_pair", "is_camera_frames"]

#: the authors' LIBERO path: frames at 256, augmented, then resized to 224 for the VAE
_AUTHORS_RAW, _AUTHORS_VAE = 256, 224


def frame_size_pair(size: int | Sequence[int] | None) -> tuple[int, int] | None:
    """``(H, W)`` from an int (square), a pair, or ``None``.

    Examples:
        >>> frame_size_pair(224), frame_size_pair([128, 256]), frame_size_pair(None)
        ((224, 224), (128, 256), None)
    """
    if size is None:
        return None
    pair = (int(size), int(size)) if isinstance(size, int) else tuple(int(s) for s in size)
    if len(pair) != 2 or min(pair) < 1:
        raise ValueError(f"image_size must be a positive int or (H, W), got {size!r}.")
    return pair  # type: ignore[return-value]


def stored_frame_size(image_size: int, augment: str = "none") -> int:
    """The side a run's frames are stored at: the VAE's input size, or larger when raw frames are augmented first.

    Args:
        image_size: side of each camera fed to the VAE (``cfg.data.image_size``).
        augment: ``cfg.data.augment``; ``"online"`` / ``"cached"`` augment the
            raw frames before the resize to ``image_size``: at the authors'
            224 that is their 256 -> 224 path, so the frames stay at 256.
            Other sizes store ``image_size`` (never upsampling frames that
            were recorded at the run's size, as the tutorial's are).

    Examples:
        >>> stored_frame_size(224), stored_frame_size(224, "online"), stored_frame_size(64, "cached")
        (224, 256, 64)
    """
    if augment in ("online", "cached") and int(image_size) == _AUTHORS_VAE:
        return _AUTHORS_RAW
    return int(image_size)


def is_camera_frames(value: torch.Tensor) -> bool:
    """True for ``uint8 [T, 3, H, W]`` camera frames (what the readers return for image / video features)."""
    return value.dtype == torch.uint8 and value.ndim == 4 and value.shape[1] == 3


def resize_frames(frames: torch.Tensor, size: int | Sequence[int]) -> torch.Tensor:
    """Resize ``uint8 [..., 3, H, W]`` frames as the evaluation environments do (bilinear, antialiased, rounded).

    Args:
        frames: ``uint8`` camera frames, channels first.
        size: target side or ``(H, W)``.

    Returns:
        ``uint8 [..., 3, *size]`` (the input itself when it already has that size).

    Examples:
        >>> resize_frames(torch.full((2, 3, 256, 256), 7, dtype=torch.uint8), 224).shape
        torch.Size([2, 3, 224, 224])
    """
    pair = frame_size_pair(size)
    if frames.dtype != torch.uint8:
        raise TypeError(f"resize_frames: expected uint8 frames, got {frames.dtype}.")
    if frames.ndim < 3:
        raise ValueError(f"resize_frames: expected [..., C, H, W] frames, got shape {tuple(frames.shape)}.")
    if tuple(frames.shape[-2:]) == pair:
        return frames
    lead = frames.shape[:-3]
    flat = frames.reshape(-1, *frames.shape[-3:]).float()
    # the same call as nowwam.envs.image.resize_uint8, so train and eval pixels match bit for bit
    out = F.interpolate(flat, size=pair, mode="bilinear", antialias=True, align_corners=False)
    return out.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, frames.shape[-3], *pair)
