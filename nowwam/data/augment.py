"""The authors' image augmentation, as a TorchRL transform.

Per training sample (the gating of the authors' LIBERO recipe):

1. one coin with probability ``p`` (0.65) decides whether the sample is
   augmented at all; a sample that loses the coin comes back bit-identical
   (about 35 % of samples);
2. if augmenting, *each camera separately* draws one of
   ``{corruption, colour, both, both}`` (so colour and noise each happen with
   probability 3/4, both with 1/2);
3. in this order: **photometric** (colour: brightness 0.3, contrast 0.3,
   saturation 0.25, hue 0.04 in a random order per image, then gamma
   ``U(0.8, 1.25)``, then exposure ``2 ** U(-0.25, 0.25)``), **noise**
   (corruption: Gaussian, std 0.015 in ``[0, 1]`` units), **crop** (always
   when augmenting: a window of side fraction ``U(0.92, 1)``, aspect kept,
   resized back) and **rotate** (always when augmenting: ``U(-8, 8)`` degrees,
   uncovered pixels filled with one scalar: the mean over all channels of the
   cropped image).

Values are clamped to ``[0, 1]`` inside each colour-jitter op and before the
gamma, as torchvision's ops that the authors call do, but not after exposure
or noise: once, at the end. As the authors' ``VideoAugmentation``
(github xmz111/NowWAM, ``training/_core/datasets/lerobot/transforms/image.py``),
it is meant to run on each camera *after* the resize to the model's input size
(:class:`~nowwam.data.online_augment.AugmentAndEncode` does so), so the noise
std and the crop/rotation act at 224 x 224 whatever the stored resolution.

All random draws come from one CPU ``torch.Generator`` (reproducible on any
device); the image arithmetic runs on the images' device. The primitive
operations live in :mod:`nowwam.data.augment_ops` (plain torch; see there why
not torchvision).

The transform runs wherever a batch passes -- in a replay buffer, in
:class:`~nowwam.data.online_augment.AugmentAndEncode` before the VAE, or on
its own. It does not look at ``self.training``.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.batch_slice import current_slice, draw_global
from nowwam.data import augment_ops as ops
from nowwam.data.augment_ops import hsv_to_rgb, rgb_to_hsv
from nowwam.data.generator_state import GeneratorState
from nowwam.camera_images import concat_cameras
from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

__all__ = ["ImageAugment", "AugmentDraws", "ConcatCameras", "rgb_to_hsv", "hsv_to_rgb"]

#: the per-camera choice when augmenting: 0 corruption, 1 colour, 2 and 3 both
CHOICES = ("corruption", "colour", "both", "both")
_JITTER = ("brightness", "contrast", "saturation", "hue")


@dataclass
class AugmentDraws:
    """The random parameters of one camera of ``n`` samples (all ``[n]`` CPU tensors)."""

    augment: torch.Tensor  #: bool, the per-sample coin
    choice: torch.Tensor  #: long index into :data:`CHOICES`
    order: torch.Tensor  #: long ``[n, 4]``: a permutation of the jitter ops
    brightness: torch.Tensor
    contrast: torch.Tensor
    saturation: torch.Tensor
    hue: torch.Tensor
    gamma: torch.Tensor
    exposure: torch.Tensor  #: multiplicative factor ``2 ** ev``
    side: torch.Tensor  #: crop side fraction
    cx: torch.Tensor
    cy: torch.Tensor
    angle: torch.Tensor  #: degrees

    @property
    def colour(self) -> torch.Tensor:
        return self.augment & (self.choice != 0)

    @property
    def noise(self) -> torch.Tensor:
        return self.augment & (self.choice != 1)


class ImageAugment(GeneratorState, Transform):
    """The authors' per-sample augmentation of camera images (see the module docstring).

    Args:
        in_keys: image keys ``[*B, 3, H, W]`` (``uint8``, or float in
            ``[0, 1]``), written back in their own dtype. All keys share the
            per-sample coin; every other draw is per camera. Defaults to the
            agent-view and wrist cameras.
        p: probability that a sample is augmented (one coin per sample).
        brightness / contrast / saturation: jitter strengths ``x``: factors
            ``U(1 - x, 1 + x)``.
        hue: hue shift ``U(-x, x)`` of a full turn.
        gamma: ``(low, high)`` range of the gamma exponent.
        exposure_ev: maximum absolute exposure change in stops.
        noise_std: std of the additive Gaussian noise.
        crop_side: ``(low, high)`` range of the crop's side fraction.
        rotation_deg: maximum absolute rotation.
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
        p: float = 0.65,
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.25,
        hue: float = 0.04,
        gamma: tuple[float, float] = (0.8, 1.25),
        exposure_ev: float = 0.25,
        noise_std: float = 0.015,
        crop_side: tuple[float, float] = (0.92, 1.0),
        rotation_deg: float = 8.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        if isinstance(p, dict) or not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"ImageAugment: p is the per-sample probability, a float in [0, 1]; got {p!r}.")
        if not 0.0 < crop_side[0] <= crop_side[1] <= 1.0:
            raise ValueError(f"ImageAugment: crop_side must satisfy 0 < low <= high <= 1, got {crop_side}.")
        if not 0.0 < gamma[0] <= gamma[1]:
            raise ValueError(f"ImageAugment: gamma must satisfy 0 < low <= high, got {gamma}.")
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0.0 <= v < 1.0:
                raise ValueError(f"ImageAugment: {name} must lie in [0, 1), got {v}.")
        if not 0.0 <= hue <= 0.5:
            raise ValueError(f"ImageAugment: hue must lie in [0, 0.5], got {hue}.")
        if noise_std < 0 or exposure_ev < 0 or rotation_deg < 0:
            raise ValueError("ImageAugment: noise_std, exposure_ev and rotation_deg must be >= 0.")
        self.p = float(p)
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, hue
        self.gamma = tuple(gamma)
        self.exposure_ev = float(exposure_ev)
        self.noise_std = float(noise_std)
        self.crop_side = tuple(crop_side)
        self.rotation_deg = float(rotation_deg)
        self.generator = generator

    def fingerprint(self) -> str:
        """A string naming every parameter (part of augmented-cache keys)."""
        return (f"authors-aug(p={self.p},b={self.brightness},c={self.contrast},s={self.saturation},h={self.hue},"
                f"g={self.gamma},ev={self.exposure_ev},n={self.noise_std},crop={self.crop_side},rot={self.rotation_deg})")

    # the generator's state travels with checkpoints (Trainer extra_state): exact resume

    # -- random draws (CPU generator) -------------------------------------------
    # inside a per-rank batch slice (nowwam.batch_slice) every per-sample draw is made for the global batch
    # and sliced, so the generator advances as in one process and each row gets its one-process values
    def _u(self, n: int, low: float, high: float) -> torch.Tensor:
        return draw_global(lambda k: low + (high - low) * torch.rand(k, generator=self.generator), n)

    def draw_coin(self, n: int) -> torch.Tensor:
        """The per-sample coin: True = augment."""
        sl = current_slice()
        if sl is not None and n == sl.rows and sl.rows != sl.size:
            full = torch.rand(sl.size, generator=self.generator) < self.p
            self._global_coin = full  # the noise draw of _apply needs the global count of augmented rows
            return full[sl.start : sl.stop]
        return torch.rand(n, generator=self.generator) < self.p

    def _noise_rows(self, n: int) -> tuple[int, int] | None:
        """In a batch slice: (augmented rows before the slice, augmented rows of the global batch)."""
        sl, coin = current_slice(), getattr(self, "_global_coin", None)
        if sl is None or coin is None or n != sl.rows or coin.numel() != sl.size or sl.rows == sl.size:
            return None
        return int(coin[: sl.start].sum()), int(coin.sum())

    def draw(self, n: int, coin: torch.Tensor | None = None) -> AugmentDraws:
        """All random parameters of one camera of ``n`` samples."""
        coin = self.draw_coin(n) if coin is None else coin.reshape(-1).to("cpu", torch.bool)
        if coin.shape != (n,):
            raise ValueError(f"ImageAugment: coin must have {n} entries, got {tuple(coin.shape)}.")
        return AugmentDraws(
            augment=coin,
            choice=draw_global(lambda k: torch.randint(0, len(CHOICES), (k,), generator=self.generator), n),
            order=draw_global(lambda k: torch.argsort(torch.rand(k, len(_JITTER), generator=self.generator), dim=1), n),
            brightness=self._u(n, 1 - self.brightness, 1 + self.brightness),
            contrast=self._u(n, 1 - self.contrast, 1 + self.contrast),
            saturation=self._u(n, 1 - self.saturation, 1 + self.saturation),
            hue=self._u(n, -self.hue, self.hue),
            gamma=self._u(n, *self.gamma),
            exposure=2.0 ** self._u(n, -self.exposure_ev, self.exposure_ev),
            side=self._u(n, *self.crop_side),
            cx=self._u(n, -1.0, 1.0),
            cy=self._u(n, -1.0, 1.0),
            angle=self._u(n, -self.rotation_deg, self.rotation_deg),
        )

    # -- the pipeline on float [n, 3, H, W] in [0, 1] ----------------------------
    def _photometric(self, x: torch.Tensor, d: AugmentDraws) -> torch.Tensor:
        fns = {"brightness": ops.adjust_brightness, "contrast": ops.adjust_contrast,
               "saturation": ops.adjust_saturation, "hue": ops.adjust_hue}
        # jitter ops in each image's own random order: at position k, every image
        # applies the op its permutation puts there
        for k in range(len(_JITTER)):
            for j, name in enumerate(_JITTER):
                if name == "hue" and self.hue == 0:
                    continue
                rows = (d.order[:, k] == j).nonzero().flatten()
                if rows.numel():
                    x[rows.to(x.device)] = fns[name](x[rows.to(x.device)], getattr(d, name)[rows])
        x = x.clamp(0, 1) ** d.gamma.to(x.device, x.dtype).view(-1, 1, 1, 1)
        # exposure is not clamped: as the authors', values are clamped once, after the rotation
        return x * d.exposure.to(x.device, x.dtype).view(-1, 1, 1, 1)

    def _apply(self, x: torch.Tensor, d: AugmentDraws) -> torch.Tensor:
        sel = d.augment.nonzero().flatten()
        rows = self._noise_rows(d.augment.numel())
        if sel.numel() == 0:
            if rows is not None and rows[1] and self.noise_std > 0:  # other ranks' rows draw noise in one process
                torch.randn((rows[1], *x.shape[1:]), generator=self.generator)
            return x
        dev = x.device
        y = x[sel.to(dev)].clone()
        sub = AugmentDraws(**{f: getattr(d, f)[sel] for f in d.__dataclass_fields__})
        colour = sub.colour.nonzero().flatten()
        if colour.numel():
            part = AugmentDraws(**{f: getattr(sub, f)[colour] for f in sub.__dataclass_fields__})
            y[colour.to(dev)] = self._photometric(y[colour.to(dev)], part)
        if self.noise_std > 0:
            noisy = sub.noise.to(dev, y.dtype).view(-1, 1, 1, 1)
            if rows is None:
                noise = torch.randn(y.shape, generator=self.generator)
            else:  # the global batch's noise, this slice's augmented rows
                noise = torch.randn((rows[1], *y.shape[1:]), generator=self.generator)[rows[0] : rows[0] + len(sel)]
            noise = noise.to(dev, y.dtype)
            y = y + noisy * self.noise_std * noise
        y = ops.crop_resize(y, sub.side, sub.cx, sub.cy)
        y = ops.rotate_mean_fill(y, sub.angle).clamp(0, 1)  # the one clamp, at the end (as the authors')
        out = x.clone()
        out[sel.to(dev)] = y
        return out

    def augment(self, images: torch.Tensor, coin: torch.Tensor | None = None) -> torch.Tensor:
        """Augment ``[*B, 3, H, W]`` (uint8 or float in ``[0, 1]``); ``coin`` ``[*B]`` overrides the coin."""
        if images.ndim < 3 or images.shape[-3] != 3:
            raise ValueError(f"ImageAugment: images must be [*B, 3, H, W], got shape {tuple(images.shape)}.")
        if images.dtype != torch.uint8 and not torch.is_floating_point(images):
            raise TypeError(f"ImageAugment: images must be uint8 or float, got {images.dtype}.")
        batch = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        x = flat.float() / 255.0 if images.dtype == torch.uint8 else flat
        d = self.draw(flat.shape[0], coin)
        y = self._apply(x, d)
        if images.dtype == torch.uint8:
            out = flat.clone()
            rows = d.augment.nonzero().flatten().to(flat.device)
            # only augmented rows go through the float round trip: the others stay bit-identical
            out[rows] = (y[rows] * 255.0).round().clamp(0, 255).to(torch.uint8)
            y = out
        return y.reshape(*batch, *y.shape[-3:])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        coin = None
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"ImageAugment: missing image key {key!r}; available: {sorted(map(str, tensordict.keys(True, True)))}.")
            lead = value.shape[:-3].numel()
            if coin is None:  # one coin per sample, shared by all cameras
                coin = self.draw_coin(lead)
            if lead != coin.numel():
                raise ValueError(f"ImageAugment: {key!r} has {lead} images but the batch has {coin.numel()} samples.")
            tensordict.set(key, self.augment(value, coin))
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class ConcatCameras(Transform):
    """Resize the two cameras and place them side by side (agent view left).

    A transform around :func:`nowwam.camera_images.concat_cameras`:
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
        agent, wrist = (tensordict.get(k, None) for k in self.in_keys)
        for k, v in zip(self.in_keys, (agent, wrist)):
            if v is None:
                raise KeyError(f"ConcatCameras: missing camera key {k!r}.")
        tensordict.set(self.out_keys[0], concat_cameras(agent, wrist, size=self.size))
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
