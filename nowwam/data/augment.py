"""The authors' image augmentations, in plain torch, as a TorchRL transform.

Six independent operations, each applied to a sample with probability ``p``
(0.65 in the authors' LIBERO config) and with its own random parameters per
sample and per camera:

========== ======================================================
crop       random resized crop keeping ``U(0.92, 1.0)`` of the area
rotate     rotation by ``U(-8, 8)`` degrees about the centre
color      colour jitter: brightness 0.3, contrast 0.3, saturation 0.25, hue 0.04
exposure   multiply by ``2 ** U(-0.25, 0.25)`` (+-0.25 EV)
gamma      ``x ** U(0.8, 1.25)``
noise      additive Gaussian noise, std 0.015 (in ``[0, 1]`` units)
========== ======================================================

Crop and rotation are fused into one affine warp (a single bilinear
``grid_sample``), applied first; the photometric operations follow in the
order of the table. Only samples drawn for an operation are touched, so a
sample that draws nothing comes back bit-identical.

The transform runs wherever a batch passes: as a replay-buffer transform
(the intended use: the training buffer gets it, the evaluation path does not),
or on its own. It does not look at ``self.training``.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

__all__ = ["ImageAugment", "ConcatCameras", "rgb_to_hsv", "hsv_to_rgb"]

_OPS = ("crop", "rotate", "color", "exposure", "gamma", "noise")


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
    v = maxc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, v], -3)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rgb_to_hsv`."""
    h, s, v = hsv.unbind(-3)
    h6 = (h % 1.0) * 6.0
    i = h6.floor()
    f = h6 - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    i = i.long() % 6
    choices = [
        torch.stack(c, -3)
        for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))
    ]
    out = choices[0]
    for k in range(1, 6):
        out = torch.where((i == k).unsqueeze(-3), choices[k], out)
    return out


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])


class ImageAugment(Transform):
    """Random geometric and photometric augmentation of camera images.

    Args:
        in_keys: image keys ``[*B, 3, H, W]`` (``uint8``, or float in
            ``[0, 1]``); each is augmented with its own draws and written back
            in its own dtype. Defaults to the agent-view and wrist cameras.
        p: probability of each operation per sample (a float for all, or a
            ``{op: p}`` dict over ``crop, rotate, color, exposure, gamma, noise``).
        brightness / contrast / saturation: jitter strengths ``x``: factors
            ``U(1 - x, 1 + x)``.
        hue: hue shift ``U(-x, x)`` of a full turn.
        gamma: ``(low, high)`` range of the gamma exponent.
        noise_std: std of the additive Gaussian noise.
        crop_scale: ``(low, high)`` fraction of the area kept by the crop
            (aspect ratio preserved, position uniform).
        rotation_deg: maximum absolute rotation.
        exposure_ev: maximum absolute exposure change in stops.
        generator: ``torch.Generator`` (CPU) for reproducible draws.

    Examples:
        >>> from tensordict import TensorDict
        >>> aug = ImageAugment(in_keys=["img"], generator=torch.Generator().manual_seed(0))
        >>> td = TensorDict({"img": torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8)}, [4])
        >>> out = aug(td.clone())
        >>> out["img"].dtype, out["img"].shape
        (torch.uint8, torch.Size([4, 3, 16, 16]))

        With ``p=0`` nothing changes:

        >>> torch.equal(ImageAugment(in_keys=["img"], p=0.0)(td.clone())["img"], td["img"])
        True
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY),
        *,
        p: float | dict[str, float] = 0.65,
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.25,
        hue: float = 0.04,
        gamma: tuple[float, float] = (0.8, 1.25),
        noise_std: float = 0.015,
        crop_scale: tuple[float, float] = (0.92, 1.0),
        rotation_deg: float = 8.0,
        exposure_ev: float = 0.25,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        probs = {op: float(p) for op in _OPS} if not isinstance(p, dict) else {op: float(p.get(op, 0.0)) for op in _OPS}
        if isinstance(p, dict) and set(p) - set(_OPS):
            raise ValueError(f"ImageAugment: unknown ops {sorted(set(p) - set(_OPS))}; expected a subset of {_OPS}.")
        for op, v in probs.items():
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"ImageAugment: probability of {op!r} must lie in [0, 1], got {v}.")
        if not 0.0 < crop_scale[0] <= crop_scale[1] <= 1.0:
            raise ValueError(f"ImageAugment: crop_scale must satisfy 0 < low <= high <= 1, got {crop_scale}.")
        if not 0.0 < gamma[0] <= gamma[1]:
            raise ValueError(f"ImageAugment: gamma must satisfy 0 < low <= high, got {gamma}.")
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0.0 <= v < 1.0:
                raise ValueError(f"ImageAugment: {name} must lie in [0, 1), got {v}.")
        if not 0.0 <= hue <= 0.5:
            raise ValueError(f"ImageAugment: hue must lie in [0, 0.5], got {hue}.")
        self.p = probs
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, hue
        self.gamma = tuple(gamma)
        self.noise_std = float(noise_std)
        self.crop_scale = tuple(crop_scale)
        self.rotation_deg = float(rotation_deg)
        self.exposure_ev = float(exposure_ev)
        self.generator = generator

    # -- random draws (CPU generator, moved to the data's device) -------------
    def _rand(self, n: int, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, generator=self.generator)

    def _draw(self, op: str, n: int) -> torch.Tensor:
        return torch.rand(n, generator=self.generator) < self.p[op]

    # -- operations on float [n, 3, H, W] in [0, 1] ------------------------------
    def _warp(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        do_crop, do_rot = self._draw("crop", n), self._draw("rotate", n)
        side = torch.where(do_crop, self._rand(n, *self.crop_scale).sqrt(), torch.ones(n))
        # the crop window stays inside the image: centre offset within (1 - side)
        tx = torch.where(do_crop, self._rand(n, -1.0, 1.0) * (1 - side), torch.zeros(n))
        ty = torch.where(do_crop, self._rand(n, -1.0, 1.0) * (1 - side), torch.zeros(n))
        angle = torch.where(do_rot, self._rand(n, -1.0, 1.0) * math.radians(self.rotation_deg), torch.zeros(n))
        sel = (do_crop | do_rot).nonzero().flatten()
        if sel.numel() == 0:
            return x
        cos, sin = angle[sel].cos(), angle[sel].sin()
        # rotation in pixel units expressed in normalised coords: S^-1 R S, S = diag(w, h)
        theta = torch.zeros(sel.numel(), 2, 3)
        theta[:, 0, 0] = cos * side[sel]
        theta[:, 0, 1] = -sin * side[sel] * h / w
        theta[:, 1, 0] = sin * side[sel] * w / h
        theta[:, 1, 1] = cos * side[sel]
        theta[:, 0, 2] = tx[sel]
        theta[:, 1, 2] = ty[sel]
        theta = theta.to(x.device, x.dtype)
        grid = F.affine_grid(theta, [sel.numel(), 3, h, w], align_corners=False)
        out = x.clone()
        out[sel.to(x.device)] = F.grid_sample(x[sel.to(x.device)], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out

    def _per_sample(self, op: str, n: int, values: torch.Tensor, identity: float, x: torch.Tensor) -> torch.Tensor:
        do = self._draw(op, n)
        return torch.where(do, values, torch.full_like(values, identity)).to(x.device, x.dtype).view(n, 1, 1, 1)

    def _color(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        do = self._draw("color", n)
        b = self._rand(n, 1 - self.brightness, 1 + self.brightness)
        c = self._rand(n, 1 - self.contrast, 1 + self.contrast)
        s = self._rand(n, 1 - self.saturation, 1 + self.saturation)
        hshift = self._rand(n, -self.hue, self.hue)
        sel = do.nonzero().flatten()
        if sel.numel() == 0:
            return x
        dev = x.device
        y = x[sel.to(dev)]
        view = lambda t: t[sel].to(dev, x.dtype).view(-1, 1, 1, 1)  # noqa: E731
        y = (y * view(b)).clamp(0, 1)
        mean = _gray(y).mean(dim=(-3, -2, -1), keepdim=True)
        y = ((y - mean) * view(c) + mean).clamp(0, 1)
        g = _gray(y)
        y = ((y - g) * view(s) + g).clamp(0, 1)
        if self.hue > 0:
            hsv = rgb_to_hsv(y)
            hsv = torch.cat([(hsv[:, :1] + view(hshift)) % 1.0, hsv[:, 1:]], 1)
            y = hsv_to_rgb(hsv).clamp(0, 1)
        out = x.clone()
        out[sel.to(dev)] = y
        return out

    def augment(self, images: torch.Tensor) -> torch.Tensor:
        """Augment a batch ``[*B, 3, H, W]`` (uint8 or float in ``[0, 1]``)."""
        if images.ndim < 3 or images.shape[-3] != 3:
            raise ValueError(f"ImageAugment: images must be [*B, 3, H, W], got shape {tuple(images.shape)}.")
        batch = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        if images.dtype == torch.uint8:
            x = flat.float() / 255.0
        elif torch.is_floating_point(images):
            x = flat
        else:
            raise TypeError(f"ImageAugment: images must be uint8 or float, got {images.dtype}.")
        n = x.shape[0]
        x = self._warp(x)
        x = self._color(x)
        if self.exposure_ev > 0:
            x = (x * self._per_sample("exposure", n, 2.0 ** self._rand(n, -self.exposure_ev, self.exposure_ev), 1.0, x)).clamp(0, 1)
        g = self._per_sample("gamma", n, self._rand(n, *self.gamma), 1.0, x)
        x = x.clamp_min(0) ** g
        if self.noise_std > 0:
            do = self._per_sample("noise", n, torch.ones(n), 0.0, x)
            noise = torch.randn(x.shape, generator=self.generator).to(x.device, x.dtype)
            x = (x + do * self.noise_std * noise).clamp(0, 1)
        if images.dtype == torch.uint8:
            out = (x * 255.0).round().to(torch.uint8)
            # samples that drew nothing must stay bit-identical (no float round trip)
            unchanged = (x == flat.float() / 255.0).flatten(1).all(1)
            out[unchanged] = flat[unchanged]
            x = out
        return x.reshape(*batch, *x.shape[-3:])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"ImageAugment: missing image key {key!r}; available: {sorted(map(str, tensordict.keys(True, True)))}.")
            tensordict.set(key, self.augment(value))
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class ConcatCameras(Transform):
    """Resize the two cameras and place them side by side (agent view left).

    A transform around :func:`nowwam.modules.encoders.image.concat_cameras`:
    writes float ``[*B, 3, size, 2 * size]`` in ``[-1, 1]`` at ``out_key``,
    the VAE's pixel input (e.g. for building the latent cache).

    Args:
        in_keys: ``(agent_view_key, wrist_key)``.
        out_key: output key. Defaults to ``("observation", "pixels")``.
        size: side of each camera after resizing. Defaults to 224.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("observation", "image"): torch.zeros(2, 3, 64, 64, dtype=torch.uint8),
        ...                  ("observation", "wrist_image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8)}, [2])
        >>> ConcatCameras(size=16)(td)["observation", "pixels"].shape
        torch.Size([2, 3, 16, 32])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY),
        out_key: NestedKey = ("observation", "pixels"),
        *,
        size: int = 224,
    ) -> None:
        if len(in_keys) != 2:
            raise ValueError(f"ConcatCameras: expected two camera keys, got {list(in_keys)}.")
        super().__init__(in_keys=list(in_keys), out_keys=[out_key])
        self.size = size

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from nowwam.modules.encoders.image import concat_cameras

        agent, wrist = (tensordict.get(k, None) for k in self.in_keys)
        for k, v in zip(self.in_keys, (agent, wrist)):
            if v is None:
                raise KeyError(f"ConcatCameras: missing camera key {k!r}.")
        tensordict.set(self.out_keys[0], concat_cameras(agent, wrist, size=self.size))
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
