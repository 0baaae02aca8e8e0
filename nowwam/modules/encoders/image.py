"""Image side of the observation encoders: two cameras in, one VAE latent out.

NowWAM sees the agent-view and the wrist camera as a single image: each is
resized to ``224 x 224`` and the two are placed side by side (``224 x 448``).
That image is encoded by the frozen VAE of the video backbone into the latent
the backbone denoises:

* :class:`Flux2LatentEncoder` (FLUX.2 klein): ``AutoencoderKLFlux2`` at 8x,
  2x2 patchify, batch-norm statistics normalisation -> ``[B, 128, 14, 28]``.
* :class:`ZImageLatentEncoder` (Z-Image): ``AutoencoderKL`` at 8x with the
  shift/scale convention -> ``[B, 16, 28, 56]``.

:class:`LatentEncoderModule` glues :func:`concat_cameras` and an encoder into a
TensorDict module that reads the observation keys and writes
:data:`~nowwam.keys.LATENT_KEY`. The pixel helpers (:func:`concat_cameras`,
:func:`to_signed_pixels`) live in the floor-0 :mod:`nowwam.camera_images`, which
the data pipeline shares, and are re-exported here.
"""
from __future__ import annotations

import inspect
import os
from typing import Any, ClassVar

import torch
from diffusers import AutoencoderKL, AutoencoderKLFlux2
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from nowwam.camera_images import concat_cameras, to_signed_pixels
from nowwam.keys import IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY

__all__ = [
    "concat_cameras",
    "to_signed_pixels",
    "Flux2LatentEncoder",
    "ZImageLatentEncoder",
    "LatentEncoderModule",
]


# -- VAE encoders ----------------------------------------------------------------
def _check_pretrained_path(path: str | os.PathLike, subfolder: str | None) -> str:
    """Fail early, with the path in the message, when a *local* checkpoint is missing."""
    path = os.fspath(path)
    looks_local = os.path.isabs(path) or path.startswith((".", "~")) or os.path.exists(path)
    if not looks_local:
        return path  # a hub id: let the library resolve it
    root = os.path.expanduser(path)
    target = os.path.join(root, subfolder) if subfolder else root
    if not os.path.isfile(os.path.join(target, "config.json")):
        raise FileNotFoundError(
            f"No pretrained model at {target!r}: expected a config.json there "
            f"(path={path!r}, subfolder={subfolder!r})."
        )
    return root


class _VAELatentEncoder(nn.Module):
    """Shared plumbing: input checks, (de)serialisation and tiny random configs."""

    vae_class: ClassVar[type]
    #: Smallest config that still downsamples 8x (4 blocks); overridable in ``tiny``.
    _tiny_config: ClassVar[dict[str, Any]]

    def __init__(self, vae: nn.Module) -> None:
        super().__init__()
        if not isinstance(vae, self.vae_class):
            raise TypeError(f"{type(self).__name__} wraps a {self.vae_class.__name__}, got {type(vae).__name__}.")
        self.vae = vae

    # -- shape contract -----------------------------------------------------
    @property
    def latent_channels(self) -> int:
        """Channels of the raw VAE latent (before any patchification)."""
        return int(self.vae.config.latent_channels)

    @property
    def vae_downsample(self) -> int:
        """Spatial downsampling of the VAE itself."""
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def out_channels(self) -> int:
        """Channels of :meth:`encode`'s output."""
        raise NotImplementedError

    @property
    def latent_channels_out(self) -> int:
        """Alias of :attr:`out_channels`."""
        return self.out_channels

    @property
    def downsample(self) -> int:
        """Pixels per latent position along each side in :meth:`encode`'s output."""
        raise NotImplementedError

    @property
    def dtype(self) -> torch.dtype:
        return self.vae.dtype

    @property
    def device(self) -> torch.device:
        return self.vae.device

    def latent_shape(self, height: int, width: int) -> tuple[int, int, int]:
        """``(C, h, w)`` of the latent of a ``height x width`` image."""
        self._check_hw(height, width)
        return self.out_channels, height // self.downsample, width // self.downsample

    def _check_hw(self, height: int, width: int) -> None:
        d = self.downsample
        if height % d or width % d:
            raise ValueError(
                f"{type(self).__name__}: image height and width must be multiples of {d}, got {height}x{width}."
            )

    def _check_pixels(self, pixels: Tensor) -> Tensor:
        name = f"{type(self).__name__}.encode"
        if not isinstance(pixels, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(pixels).__name__}.")
        if pixels.ndim != 4 or pixels.shape[1] != 3:
            raise ValueError(f"{name}: expected pixels of shape [B, 3, H, W], got {tuple(pixels.shape)}.")
        if not torch.is_floating_point(pixels):
            raise TypeError(
                f"{name}: expected float pixels in [-1, 1], got {pixels.dtype} "
                "(use concat_cameras / to_signed_pixels for uint8 images)."
            )
        self._check_hw(pixels.shape[-2], pixels.shape[-1])
        return pixels.to(device=self.device, dtype=self.dtype)

    def _check_latent(self, latent: Tensor) -> Tensor:
        name = f"{type(self).__name__}.decode"
        if not isinstance(latent, Tensor) or not torch.is_floating_point(latent):
            raise TypeError(f"{name}: expected a floating torch.Tensor latent.")
        if latent.ndim != 4 or latent.shape[1] != self.out_channels:
            raise ValueError(
                f"{name}: expected a latent of shape [B, {self.out_channels}, h, w], got {tuple(latent.shape)}."
            )
        return latent.to(device=self.device, dtype=self.dtype)

    def forward(self, pixels: Tensor) -> Tensor:
        return self.encode(pixels)

    def encode(self, pixels: Tensor) -> Tensor:
        raise NotImplementedError

    def decode(self, latent: Tensor) -> Tensor:
        raise NotImplementedError

    def _posterior_mode(self, pixels: Tensor) -> Tensor:
        # The mode (= mean) of the posterior: encoding is deterministic, as in
        # the pipelines' ``retrieve_latents(..., sample_mode="argmax")``.
        return self.vae.encode(pixels).latent_dist.mode()

    # -- construction ---------------------------------------------------------
    @classmethod
    def from_pretrained(cls, path_or_hub_id: str | os.PathLike, subfolder: str | None = "vae", **kwargs: Any):
        """Load the VAE with diffusers' ``from_pretrained`` and wrap it.

        Args:
            path_or_hub_id: a local pipeline folder, or a hub id where there is
                network access (e.g. the pipeline repo of the backbone).
            subfolder: folder of the VAE inside the pipeline; ``None`` when
                ``path_or_hub_id`` is the VAE folder itself. Defaults to ``"vae"``.
            **kwargs: forwarded to diffusers (``torch_dtype``, ``revision``, ...).

        Raises:
            FileNotFoundError: a local path without a ``config.json`` in the
                expected folder.
        """
        root = _check_pretrained_path(path_or_hub_id, subfolder)
        if subfolder:
            kwargs["subfolder"] = subfolder
        vae = cls.vae_class.from_pretrained(root, **kwargs)
        return cls(vae.eval())

    def save_pretrained(self, directory: str | os.PathLike, subfolder: str | None = "vae", **kwargs: Any) -> str:
        """Write the VAE where :meth:`from_pretrained` (same ``subfolder``) finds it; returns that folder."""
        target = os.path.join(os.fspath(directory), subfolder) if subfolder else os.fspath(directory)
        self.vae.save_pretrained(target, **kwargs)
        return target

    @classmethod
    def tiny(cls, seed: int = 0, **overrides: Any):
        """A randomly initialised VAE of the same class, small enough for CPU tests.

        It keeps four blocks, i.e. the real 8x VAE downsampling, so shapes match
        the real model's for the same image size.

        Args:
            seed: seed of the random weights (the global RNG is left untouched).
            **overrides: any keyword of the diffusers VAE constructor.

        Raises:
            ValueError: an override that the VAE constructor does not take.
        """
        cfg = dict(cls._tiny_config)
        unknown = set(overrides) - set(inspect.signature(cls.vae_class.__init__).parameters)
        if unknown:
            raise ValueError(f"{cls.__name__}.tiny: unknown {cls.vae_class.__name__} option(s) {sorted(unknown)}.")
        cfg.update(overrides)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            vae = cls.vae_class(**cfg)
            cls._randomise_stats(vae)
        return cls(vae.eval())

    @staticmethod
    def _randomise_stats(vae: nn.Module) -> None:
        """Hook for configs whose non-parameter statistics should not stay trivial."""

    def extra_repr(self) -> str:
        return f"out_channels={self.out_channels}, downsample={self.downsample}"


class Flux2LatentEncoder(_VAELatentEncoder):
    """FLUX.2 VAE encoder: ``[-1, 1]`` pixels -> normalised, 2x2-patchified latent.

    Mirrors ``Flux2KleinPipeline._encode_vae_image``: posterior mode of
    ``AutoencoderKLFlux2``, 2x2 patchify (``C -> 4C`` at half resolution), then
    ``(x - bn.running_mean) / sqrt(bn.running_var + batch_norm_eps)`` with the
    VAE's own batch-norm statistics. :meth:`decode` inverts the three steps.
    With the real VAE (32 latent channels, 8x) a ``224 x 448`` image gives
    ``[B, 128, 14, 28]``, i.e. 392 backbone tokens.

    Args:
        vae: a diffusers ``AutoencoderKLFlux2`` (left unchanged).

    Examples:
        >>> import torch
        >>> enc = Flux2LatentEncoder.tiny()
        >>> enc.out_channels, enc.downsample
        (128, 16)
        >>> z = enc.encode(torch.zeros(1, 3, 32, 64))
        >>> z.shape
        torch.Size([1, 128, 2, 4])
        >>> enc.decode(z).shape
        torch.Size([1, 3, 32, 64])
    """

    vae_class = AutoencoderKLFlux2
    _tiny_config = dict(
        block_out_channels=(4, 8, 8, 8),
        layers_per_block=1,
        norm_num_groups=4,
        latent_channels=32,
        sample_size=64,
    )

    def __init__(self, vae: AutoencoderKLFlux2) -> None:
        super().__init__(vae)
        patch = tuple(vae.config.patch_size)
        if patch != (2, 2):
            # The pipeline's (un)patchify is hard-wired to 2x2.
            raise ValueError(f"Flux2LatentEncoder: expected a VAE with patch_size (2, 2), got {patch}.")

    @property
    def out_channels(self) -> int:
        return 4 * self.latent_channels

    @property
    def downsample(self) -> int:
        return 2 * self.vae_downsample

    @staticmethod
    def patchify(latents: Tensor) -> Tensor:
        """``[B, C, H, W] -> [B, 4C, H/2, W/2]``, channel order ``(c, dy, dx)`` as in diffusers."""
        b, c, h, w = latents.shape
        x = latents.view(b, c, h // 2, 2, w // 2, 2).permute(0, 1, 3, 5, 2, 4)
        return x.reshape(b, c * 4, h // 2, w // 2)

    @staticmethod
    def unpatchify(latents: Tensor) -> Tensor:
        """Inverse of :meth:`patchify`."""
        b, c, h, w = latents.shape
        x = latents.reshape(b, c // 4, 2, 2, h, w).permute(0, 1, 4, 2, 5, 3)
        return x.reshape(b, c // 4, h * 2, w * 2)

    def _bn_stats(self, like: Tensor) -> tuple[Tensor, Tensor]:
        bn = self.vae.bn
        mean = bn.running_mean.view(1, -1, 1, 1).to(like.device, like.dtype)
        std = torch.sqrt(bn.running_var.view(1, -1, 1, 1) + self.vae.config.batch_norm_eps).to(like.device, like.dtype)
        return mean, std

    def encode(self, pixels: Tensor) -> Tensor:
        """``[B, 3, H, W]`` in ``[-1, 1]`` -> ``[B, 4 * latent_channels, H/16, W/16]``."""
        x = self._check_pixels(pixels)
        latents = self.patchify(self._posterior_mode(x))
        mean, std = self._bn_stats(latents)
        return (latents - mean) / std

    def decode(self, latent: Tensor) -> Tensor:
        """Latent from :meth:`encode` -> pixels ``[B, 3, 16h, 16w]`` (roughly ``[-1, 1]``, unclamped)."""
        z = self._check_latent(latent)
        mean, std = self._bn_stats(z)
        return self.vae.decode(self.unpatchify(z * std + mean)).sample

    @staticmethod
    def _randomise_stats(vae: nn.Module) -> None:
        # Fresh BatchNorm stats are (0, 1), which would make a wrong
        # normalisation invisible; give the tiny VAE non-trivial ones.
        n = vae.bn.running_mean.numel()
        vae.bn.running_mean.copy_(0.1 * torch.randn(n))
        vae.bn.running_var.copy_(0.5 + torch.rand(n))


class ZImageLatentEncoder(_VAELatentEncoder):
    """Z-Image VAE encoder: ``[-1, 1]`` pixels -> ``(mode - shift_factor) * scaling_factor``.

    Follows the Z-Image pipelines (``AutoencoderKL``, 16 channels, 8x); decode
    is ``vae.decode(latent / scaling_factor + shift_factor)``. A VAE config
    without ``shift_factor`` uses 0. Unlike the img2img pipeline, which samples
    the posterior, encoding uses the posterior mode so that it is deterministic.

    Args:
        vae: a diffusers ``AutoencoderKL`` (left unchanged).

    Examples:
        >>> import torch
        >>> enc = ZImageLatentEncoder.tiny()
        >>> z = enc.encode(torch.zeros(2, 3, 16, 32))
        >>> z.shape
        torch.Size([2, 16, 2, 4])
        >>> enc.decode(z).shape
        torch.Size([2, 3, 16, 32])
    """

    vae_class = AutoencoderKL
    # scaling/shift of the FLUX.1-style VAE used by Z-Image.
    _tiny_config = dict(
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(4, 8, 8, 8),
        layers_per_block=1,
        norm_num_groups=4,
        latent_channels=16,
        sample_size=64,
        scaling_factor=0.3611,
        shift_factor=0.1159,
        use_quant_conv=False,
        use_post_quant_conv=False,
    )

    @property
    def out_channels(self) -> int:
        return self.latent_channels

    @property
    def downsample(self) -> int:
        return self.vae_downsample

    @property
    def scaling_factor(self) -> float:
        return float(self.vae.config.scaling_factor)

    @property
    def shift_factor(self) -> float:
        shift = self.vae.config.shift_factor
        return 0.0 if shift is None else float(shift)

    def encode(self, pixels: Tensor) -> Tensor:
        """``[B, 3, H, W]`` in ``[-1, 1]`` -> ``[B, latent_channels, H/8, W/8]``."""
        x = self._check_pixels(pixels)
        return (self._posterior_mode(x) - self.shift_factor) * self.scaling_factor

    def decode(self, latent: Tensor) -> Tensor:
        """Latent from :meth:`encode` -> pixels ``[B, 3, 8h, 8w]`` (roughly ``[-1, 1]``, unclamped)."""
        z = self._check_latent(latent)
        return self.vae.decode(z / self.scaling_factor + self.shift_factor).sample


# -- TensorDict module ----------------------------------------------------------
class LatentEncoderModule(TensorDictModuleBase):
    """Read the camera images of a tensordict and write their VAE latent.

    With ``wrist_image_key`` set, the two cameras go through
    :func:`concat_cameras`; with ``wrist_image_key=None`` the image at
    ``image_key`` is taken as already concatenated and is only mapped to
    ``[-1, 1]`` (no resizing). Leading batch dims of any rank are kept:
    ``[*B, 3, H, W] -> [*B, C, h, w]``.

    Args:
        encoder: a :class:`Flux2LatentEncoder` / :class:`ZImageLatentEncoder`
            (anything with ``encode([N, 3, H, W]) -> [N, C, h, w]``).
        image_key: agent-view image key. Defaults to :data:`~nowwam.keys.IMAGE_KEY`.
        wrist_image_key: wrist image key, or ``None`` for a single image.
            Defaults to :data:`~nowwam.keys.WRIST_IMAGE_KEY`.
        out_key: where the latent goes. Defaults to :data:`~nowwam.keys.LATENT_KEY`.
        size: per-camera side for :func:`concat_cameras`. Defaults to 224.
        trainable: if False (default) encoding runs under ``torch.no_grad()``,
            the VAE being a frozen feature extractor.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY, LATENT_KEY
        >>> module = LatentEncoderModule(Flux2LatentEncoder.tiny(), size=32)
        >>> td = TensorDict({IMAGE_KEY: torch.zeros(2, 3, 3, 48, 48, dtype=torch.uint8),
        ...                  WRIST_IMAGE_KEY: torch.zeros(2, 3, 3, 48, 48, dtype=torch.uint8)}, batch_size=[2, 3])
        >>> module(td)[LATENT_KEY].shape
        torch.Size([2, 3, 128, 2, 4])
    """

    def __init__(
        self,
        encoder: nn.Module,
        image_key: NestedKey = IMAGE_KEY,
        wrist_image_key: NestedKey | None = WRIST_IMAGE_KEY,
        out_key: NestedKey = LATENT_KEY,
        *,
        size: int = 224,
        trainable: bool = False,
    ) -> None:
        super().__init__()
        if not callable(getattr(encoder, "encode", None)):
            raise TypeError(f"LatentEncoderModule: encoder must have an encode() method, got {type(encoder).__name__}.")
        if not isinstance(size, int) or size < 1:
            raise ValueError(f"LatentEncoderModule: size must be a positive int, got {size!r}.")
        self.encoder = encoder
        self.image_key = image_key
        self.wrist_image_key = wrist_image_key
        self.in_keys = [image_key] if wrist_image_key is None else [image_key, wrist_image_key]
        self.out_keys = [out_key]
        self.size = size
        self.trainable = trainable

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"LatentEncoderModule: missing image at key {key!r}; "
                f"available keys: {sorted(map(str, tensordict.keys(True, True)))}."
            )
        return value

    def pixels(self, tensordict: TensorDictBase) -> Tensor:
        """The ``[-1, 1]`` encoder input ``[*B, 3, H, W]`` built from ``tensordict``."""
        image = self._get(tensordict, self.image_key)
        if self.wrist_image_key is None:
            return to_signed_pixels(image, name=f"LatentEncoderModule({self.image_key!r})")
        return concat_cameras(image, self._get(tensordict, self.wrist_image_key), size=self.size)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.set_grad_enabled(self.trainable and torch.is_grad_enabled()):
            pixels = self.pixels(tensordict)
            batch = pixels.shape[:-3]
            latent = self.encoder.encode(pixels.reshape(-1, *pixels.shape[-3:]))
        tensordict.set(self.out_keys[0], latent.reshape(*batch, *latent.shape[1:]))
        return tensordict
