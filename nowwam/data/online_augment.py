"""Augmentation in the training path: raw frames -> :class:`ImageAugment` -> frozen VAE.

Two ways to train on augmented frames:

* **online** (the authors' way, the default with a pretrained VAE):
  :class:`AugmentAndEncode` is a batch transform of the trainer; every sampled
  batch's raw camera frames are augmented and encoded on the training device,
  so each step sees fresh augmentations;
* **cached variants** (for CPU runs, where a VAE pass per step costs too much):
  :func:`augmented_frame_pixels` feeds :func:`~nowwam.data.build_cache` with
  ``K`` seeded augmented variants per frame (the cache key carries the
  augmentation's fingerprint and ``K``), and :class:`PickAugmentedVariant`
  picks one variant per sample at sampling time.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from nowwam.batch_slice import draw_global
from nowwam.data.augment import ImageAugment
from nowwam.data.generator_state import GeneratorState
from nowwam.camera_images import concat_cameras, resize_camera
from nowwam.keys import IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY

__all__ = ["AUGMENT_MODES", "AugmentAndEncode", "augmented_frame_pixels", "PickAugmentedVariant", "LATENT_VARIANTS_KEY"]

#: ``data.augment`` values: no augmentation, augment + encode every batch (online), or K cached variants per frame
AUGMENT_MODES = ("none", "online", "cached")

#: ``[N, K, C, h, w]`` cached latents of ``K`` augmented variants per frame
LATENT_VARIANTS_KEY: NestedKey = ("observation", "latent_variants")


class AugmentAndEncode(Transform):
    """Augment a batch's raw camera frames, encode them with the frozen VAE, write the latent.

    Args:
        encoder: the image encoder (``encode([N, 3, H, 2W] in [-1, 1]) -> latents``).
        augment: an :class:`ImageAugment` (None: encode un-augmented frames). It
            runs on each camera after the resize to ``size`` (as the authors'
            ``VideoAugmentation`` runs on the 224 x 224 frames, github
            xmz111/NowWAM), so its noise std and warps do not depend on the
            stored resolution.
        size: side of each camera fed to the VAE.
        device: where augmentation and encoding run (the training device);
            the latent is written back on the batch's device.
        in_keys: ``(agent_view_key, wrist_key)`` raw ``uint8`` frames.
        out_key: latent key. Defaults to :data:`~nowwam.keys.LATENT_KEY`.
        drop_images: remove the raw frames from the batch afterwards.

    Examples:
        >>> from tensordict import TensorDict
        >>> class Pool8(torch.nn.Module):  # stands in for the VAE (e.g. nowwam's Flux2LatentEncoder)
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.scale = torch.nn.Parameter(torch.ones(()))
        ...     def encode(self, pixels):
        ...         return torch.nn.functional.avg_pool2d(pixels, 8) * self.scale
        >>> t = AugmentAndEncode(Pool8(), ImageAugment(generator=torch.Generator().manual_seed(0)), size=32)
        >>> td = TensorDict({IMAGE_KEY: torch.zeros(2, 3, 40, 40, dtype=torch.uint8),
        ...                  WRIST_IMAGE_KEY: torch.zeros(2, 3, 40, 40, dtype=torch.uint8)}, [2])
        >>> t(td)[LATENT_KEY].shape
        torch.Size([2, 3, 4, 8])
    """

    def __init__(
        self,
        encoder,
        augment: ImageAugment | None,
        *,
        size: int = 224,
        device: torch.device | str | None = None,
        in_keys: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY),
        out_key: NestedKey = LATENT_KEY,
        drop_images: bool = True,
    ) -> None:
        if len(in_keys) != 2:
            raise ValueError(f"AugmentAndEncode: expected two camera keys, got {list(in_keys)}.")
        super().__init__(in_keys=list(in_keys), out_keys=[out_key])
        self.encoder = encoder
        self.augment = augment
        self.size = int(size)
        self.device = torch.device(device) if device is not None else None
        self.drop_images = drop_images

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cams = []
        for key in self.in_keys:
            v = tensordict.get(key, None)
            if v is None:
                raise KeyError(f"AugmentAndEncode: missing camera {key!r}; the replay buffer must keep the raw frames.")
            cams.append(v.as_subclass(torch.Tensor) if isinstance(v, torch.Tensor) else v)
        device = self.device or next(self.encoder.parameters()).device
        home = cams[0].device
        cams = [c.to(device) for c in cams]
        if self.augment is not None:
            cams = [resize_camera(c, self.size, str(k)) for c, k in zip(cams, self.in_keys)]
            coin = self.augment.draw_coin(cams[0].shape[:-3].numel())
            cams = [self.augment.augment(c, coin) for c in cams]
        with torch.no_grad():
            latent = self.encoder.encode(concat_cameras(*cams, size=self.size))
        tensordict.set(self.out_keys[0], latent.to(home, torch.float32))
        if self.drop_images:
            tensordict.exclude(*self.in_keys, inplace=True)
        return tensordict

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def augmented_frame_pixels(
    dataset,
    size: int,
    augment: ImageAugment,
    variants: int,
    *,
    seed: int = 0,
    keys: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY),
) -> Callable[[int, int], torch.Tensor]:
    """Cache inputs of ``variants`` augmented copies of every frame (item ``m`` = frame ``m // K``, copy ``m % K``).

    The draws of items ``i:j`` come from a generator seeded with ``(seed, i)``,
    so a cache rebuilt or resumed with the same ``batch_size`` is identical.
    Each camera is resized to ``size`` before it is augmented (as online).
    Use ``num_items=len(dataset) * variants`` and put
    :meth:`ImageAugment.fingerprint` and ``K`` in the cache id.
    """
    if variants < 1:
        raise ValueError(f"augmented_frame_pixels: variants must be >= 1, got {variants}.")
    for k in keys:
        if k not in dataset.data.keys(True, True):
            raise KeyError(f"augmented_frame_pixels: dataset {dataset.path} has no camera {k!r}.")
    agent, wrist = (dataset.data.get(k).as_subclass(torch.Tensor) for k in keys)
    params = _params(augment)

    def _get(i: int, j: int) -> torch.Tensor:
        frames = torch.arange(i, j) // variants
        aug = ImageAugment(**params, generator=torch.Generator().manual_seed(seed * 1_000_003 + i))
        coin = aug.draw_coin(j - i)
        a, w = (aug.augment(resize_camera(c[frames], size), coin) for c in (agent, wrist))
        return concat_cameras(a, w, size=size)

    return _get


def _params(aug: ImageAugment) -> dict:
    return dict(p=aug.p, brightness=aug.brightness, contrast=aug.contrast, saturation=aug.saturation, hue=aug.hue,
                gamma=aug.gamma, exposure_ev=aug.exposure_ev, noise_std=aug.noise_std, crop_side=aug.crop_side,
                rotation_deg=aug.rotation_deg)


class PickAugmentedVariant(GeneratorState, Transform):
    """Replace ``[B, K, ...]`` cached variants by one uniformly drawn variant per sample.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({LATENT_VARIANTS_KEY: torch.arange(6.).view(2, 3, 1)}, [2])
        >>> out = PickAugmentedVariant(generator=torch.Generator().manual_seed(0))(td)
        >>> out[LATENT_KEY].shape, LATENT_VARIANTS_KEY in out.keys(True)
        (torch.Size([2, 1]), False)
    """

    def __init__(self, in_key: NestedKey = LATENT_VARIANTS_KEY, out_key: NestedKey = LATENT_KEY, *,
                 generator: torch.Generator | None = None) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.generator = generator


    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        v = tensordict.get(self.in_keys[0], None)
        if v is None:
            raise KeyError(f"PickAugmentedVariant: missing {self.in_keys[0]!r}.")
        v = v.as_subclass(torch.Tensor)
        b, k = v.shape[:2]
        # in a per-rank slice: drawn for the global batch, this slice's picks kept (nowwam.batch_slice)
        pick = draw_global(lambda n: torch.randint(0, k, (n,), generator=self.generator), b).to(v.device)
        tensordict.set(self.out_keys[0], v[torch.arange(b, device=v.device), pick].clone())
        return tensordict.exclude(self.in_keys[0])

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
