"""Batched image operations behind :class:`~nowwam.data.ImageAugment`, in plain torch.

Every function takes float images ``[n, 3, H, W]`` in ``[0, 1]`` and one
parameter per image (a ``[n]`` tensor), so a whole batch is processed in one
call on whatever device it lives on.

Why not ``torchvision.transforms.v2``: measured here on 2026-12-14, a scratch
venv with ``pip install torch==2.13.0 torchvision==0.28.0`` resolves
``torch 2.13.0+cpu`` (the project's CPU build) beside the PyPI torchvision
wheel, which is linked against the CUDA build (``_C.so`` needs
``libtorch_cuda.so`` / ``libc10_cuda.so``); ``import torchvision`` then fails
with ``RuntimeError: operator torchvision::nms does not exist``. Besides, v2's
``ColorJitter`` draws one parameter set and one op order per call, while the
authors' recipe draws them per sample, and v2's rotation fills with a
constant rather than each image's mean.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "rgb_to_hsv",
    "hsv_to_rgb",
    "adjust_brightness",
    "adjust_contrast",
    "adjust_saturation",
    "adjust_hue",
    "crop_resize",
    "rotate_mean_fill",
]


def _col(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return v.to(x.device, x.dtype).view(-1, 1, 1, 1)


def _gray(x: torch.Tensor) -> torch.Tensor:
    return 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]


def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    """RGB in ``[0, 1]`` ``[..., 3, H, W]`` to HSV with hue in ``[0, 1)``.

    Examples:
        >>> x = torch.tensor([1.0, 0.0, 0.0]).view(3, 1, 1)
        >>> rgb_to_hsv(x).flatten().tolist()
        [0.0, 1.0, 1.0]
        >>> y = torch.rand(2, 3, 4, 4)
        >>> torch.allclose(hsv_to_rgb(rgb_to_hsv(y)), y, atol=1e-6)
        True
    """
    r, g, b = rgb.unbind(-3)
    maxc, _ = rgb.max(-3)
    minc, _ = rgb.min(-3)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, maxc], -3)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rgb_to_hsv`."""
    h, s, v = hsv.unbind(-3)
    h6 = (h % 1.0) * 6.0
    i = h6.floor()
    f = h6 - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    i = i.long() % 6
    choices = [torch.stack(c, -3) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))]
    out = choices[0]
    for k in range(1, 6):
        out = torch.where((i == k).unsqueeze(-3), choices[k], out)
    return out


def adjust_brightness(x: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """``x * factor`` per image, clamped to ``[0, 1]``."""
    return (x * _col(factor, x)).clamp(0, 1)


def adjust_contrast(x: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Blend with each image's mean grey level (``factor`` 1 = unchanged)."""
    mean = _gray(x).mean(dim=(-3, -2, -1), keepdim=True)
    return ((x - mean) * _col(factor, x) + mean).clamp(0, 1)


def adjust_saturation(x: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Blend with the per-pixel grey image (``factor`` 1 = unchanged)."""
    g = _gray(x)
    return ((x - g) * _col(factor, x) + g).clamp(0, 1)


def adjust_hue(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Rotate the hue by ``shift`` (a fraction of a full turn)."""
    hsv = rgb_to_hsv(x)
    hsv = torch.cat([(hsv[:, :1] + _col(shift, x)) % 1.0, hsv[:, 1:]], 1)
    return hsv_to_rgb(hsv).clamp(0, 1)


def crop_resize(x: torch.Tensor, side: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
    """Crop a window of ``side`` x the image's sides and resize it back (bilinear).

    Args:
        x: ``[n, 3, H, W]``.
        side: ``[n]`` side fraction in ``(0, 1]`` (aspect ratio kept).
        cx, cy: ``[n]`` window centre offset in ``[-1, 1]`` of the free margin
            (``-1`` left/top edge, ``0`` centred, ``1`` right/bottom edge).

    Examples:
        >>> x = torch.rand(2, 3, 8, 8)
        >>> torch.allclose(crop_resize(x, torch.ones(2), torch.zeros(2), torch.zeros(2)), x, atol=1e-6)
        True
    """
    n, _, h, w = x.shape
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = side
    theta[:, 1, 1] = side
    theta[:, 0, 2] = cx * (1 - side)
    theta[:, 1, 2] = cy * (1 - side)
    grid = F.affine_grid(theta.to(x.device, x.dtype), [n, 3, h, w], align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def rotate_mean_fill(x: torch.Tensor, degrees: torch.Tensor) -> torch.Tensor:
    """Rotate each image about its centre; uncovered pixels take one scalar, the image's mean over all channels.

    The authors' rotation (github xmz111/NowWAM, ``VideoAugmentation._apply_rotate``)
    fills with ``float(frames.mean())``: one value for every channel.

    Examples:
        >>> x = torch.rand(1, 3, 9, 9)
        >>> out = rotate_mean_fill(x, torch.tensor([45.0]))
        >>> torch.allclose(out[0, :, 0, 0], x[0].mean().expand(3), atol=1e-6)   # a corner is uncovered
        True
    """
    n, _, h, w = x.shape
    angle = degrees.to(torch.float32) * (math.pi / 180.0)
    cos, sin = angle.cos(), angle.sin()
    # rotation in pixel units written in normalised coordinates: S^-1 R S with S = diag(w, h)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = cos
    theta[:, 0, 1] = -sin * h / w
    theta[:, 1, 0] = sin * w / h
    theta[:, 1, 1] = cos
    grid = F.affine_grid(theta.to(x.device, x.dtype), [n, 3, h, w], align_corners=False)
    mean = x.mean(dim=(-3, -2, -1), keepdim=True)
    # bilinear sampling is linear, so sampling (x - mean) with zero padding and adding
    # the mean back fills exactly the uncovered area with the mean
    return F.grid_sample(x - mean, grid, mode="bilinear", padding_mode="zeros", align_corners=False) + mean
