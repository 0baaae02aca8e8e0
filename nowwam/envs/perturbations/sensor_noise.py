"""Sensor-noise perturbation (LIBERO-Plus "Sensor noise"), agent-view only, in torch.

Five corruptions x 10 severities in the spirit of ImageNet-C / LIBERO-Plus:
motion blur, Gaussian blur, zoom blur, glass blur and fog. Written in torch so
it runs on any render size (LIBERO-Plus' own fog/glass code assumes 256 / 224).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.keys import IMAGE_KEY

__all__ = ["NOISE_KINDS", "SensorNoise", "corrupt"]

NOISE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "glass_blur", "fog")


def _gaussian_kernel(sigma: float) -> torch.Tensor:
    radius = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    k = _gaussian_kernel(sigma)
    c = x.shape[1]
    pad = k.numel() // 2
    x = F.conv2d(F.pad(x, (pad, pad, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, pad, pad), mode="replicate"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def _motion(x: torch.Tensor, length: int, angle: float) -> torch.Tensor:
    size = 2 * length + 1
    yy, xx = torch.meshgrid(torch.arange(size) - length, torch.arange(size) - length, indexing="ij")
    # distance of each kernel cell to the blur line through the centre
    dist = (-math.sin(angle) * xx + math.cos(angle) * yy).abs()
    along = (math.cos(angle) * xx + math.sin(angle) * yy).abs() <= length
    kernel = ((dist < 0.5) & along).float()
    kernel = kernel / kernel.sum()
    c = x.shape[1]
    return F.conv2d(F.pad(x, (length,) * 4, mode="replicate"), kernel.expand(c, 1, size, size), groups=c)


def _zoom(x: torch.Tensor, max_zoom: float, steps: int = 8) -> torch.Tensor:
    h, w = x.shape[-2:]
    out = x.clone()
    for z in torch.linspace(1.0, max_zoom, steps)[1:].tolist():
        ch, cw = max(1, int(round(h / z))), max(1, int(round(w / z)))
        top, left = (h - ch) // 2, (w - cw) // 2
        crop = x[..., top : top + ch, left : left + cw]
        out = out + F.interpolate(crop, size=(h, w), mode="bilinear", align_corners=False)
    return out / steps


def _glass(x: torch.Tensor, sigma: float, delta: int, generator: torch.Generator) -> torch.Tensor:
    x = _blur(x, sigma)
    n, c, h, w = x.shape
    dy = torch.randint(-delta, delta + 1, (h, w), generator=generator)
    dx = torch.randint(-delta, delta + 1, (h, w), generator=generator)
    rows = (torch.arange(h).view(h, 1) + dy).clamp(0, h - 1)
    cols = (torch.arange(w).view(1, w) + dx).clamp(0, w - 1)
    x = x[..., rows, cols]
    return _blur(x, sigma)


def _fog(x: torch.Tensor, strength: float, generator: torch.Generator) -> torch.Tensor:
    n, c, h, w = x.shape
    fog = torch.zeros(n, 1, h, w)
    amplitude, total = 1.0, 0.0
    for cells in (2, 4, 8, 16, 32):  # fractal noise: coarse octaves dominate
        grid = torch.rand(n, 1, cells + 1, cells + 1, generator=generator)
        fog += amplitude * F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=True)
        total += amplitude
        amplitude *= 0.55
    fog = (fog / total - fog.amin((-2, -1), keepdim=True) / total)
    fog = fog / fog.amax((-2, -1), keepdim=True).clamp_min(1e-6)
    peak = x.amax((-3, -2, -1), keepdim=True)
    return (x + strength * fog) * peak / (peak + strength)


def corrupt(image: torch.Tensor, kind: str, severity: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Apply one corruption to ``uint8 [..., 3, H, W]`` images (sizes relative to 224 px).

    Examples:
        >>> img = torch.zeros(3, 32, 32, dtype=torch.uint8); img[:, :, 16:] = 255
        >>> out = corrupt(img, "gaussian_blur", 5)
        >>> out.dtype, out.shape, bool((out != img).any())
        (torch.uint8, torch.Size([3, 32, 32]), True)
    """
    if kind not in NOISE_KINDS:
        raise ValueError(f"unknown sensor noise {kind!r}; use one of {NOISE_KINDS}")
    if not isinstance(severity, int) or not 1 <= severity <= 10:
        raise ValueError(f"severity must be an int in 1..10, got {severity!r}")
    if image.dtype != torch.uint8 or image.ndim < 3 or image.shape[-3] != 3:
        raise ValueError(f"expected uint8 [..., 3, H, W] images, got {image.dtype} {tuple(image.shape)}")
    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    lead = image.shape[:-3]
    x = image.reshape(-1, *image.shape[-3:]).float() / 255.0
    scale = image.shape[-1] / 224.0
    s = severity
    if kind == "gaussian_blur":
        x = _blur(x, max(0.3, s * scale))
    elif kind == "motion_blur":
        angle = float(torch.empty(()).uniform_(-math.pi / 4, math.pi / 4, generator=generator))
        x = _motion(x, max(1, int(round((2 + 2 * s) * scale))), angle)
    elif kind == "zoom_blur":
        x = _zoom(x, 1.0 + 0.055 * s)
    elif kind == "glass_blur":
        x = _glass(x, max(0.3, (0.4 + 0.2 * s) * scale), max(1, int(round((1 + s / 2.5) * scale))), generator)
    else:
        x = _fog(x, 0.5 * s, generator)
    return (x.clamp(0, 1) * 255).round().to(torch.uint8).reshape(*lead, *image.shape[-3:])


class SensorNoise(Transform):
    """Corrupt the agent-view image (never the wrist camera) with seeded sensor noise.

    Put it in ``make_libero_env(pixel_transforms=[...])`` so it runs at render
    resolution, before the resize, as LIBERO-Plus does.

    Args:
        kind: one of :data:`NOISE_KINDS`.
        severity: 1..10 (``level`` is accepted as an alias for uniform specs).
        in_keys: images to corrupt (default: agent view only).
        seed: seed of the random parts (motion angle, glass shuffles, fog).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"image": torch.full((3, 16, 16), 100, dtype=torch.uint8),
        ...                                  "wrist_image": torch.full((3, 16, 16), 100, dtype=torch.uint8)}})
        >>> out = SensorNoise("fog", 8)._call(td)
        >>> bool((out["observation", "wrist_image"] == 100).all())
        True
    """

    def __init__(self, kind: str = "gaussian_blur", severity: int | None = None, *, level: int | None = None,
                 in_keys: Sequence[NestedKey] = (IMAGE_KEY,), seed: int | None = 0):
        severity = severity if severity is not None else (level if level is not None else 5)
        corrupt(torch.zeros(3, 8, 8, dtype=torch.uint8), kind, severity)  # validate early
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.kind, self.severity = kind, int(severity)
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _apply_transform(self, image: torch.Tensor) -> torch.Tensor:
        return corrupt(image, self.kind, self.severity, self.generator)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)
