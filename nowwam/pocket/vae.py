"""Train the pocket VAE: a small ``AutoencoderKLFlux2``, the class FLUX.2 uses.

Reconstruction (MSE) plus a small KL term, on random crops of the two-camera
frames; held-out PSNR is measured on whole frames of held-out episodes. After
training, the VAE's latent normalisation (its ``bn`` running mean / variance,
which the FLUX.2 pipeline and :class:`~nowwam.modules.encoders.Flux2LatentEncoder`
apply to the 2x2-patchified latent) is set from the training frames' latents.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import AutoencoderKLFlux2
from torch import Tensor

from nowwam.modules.encoders import Flux2LatentEncoder
from nowwam.pocket.budget import Budget, cosine_to_tenth
from nowwam.progress_bar import progress_bar

__all__ = ["VAEConfig", "make_vae", "train_vae", "set_latent_stats", "reconstruction_psnr", "save_reconstructions"]


@dataclass(frozen=True)
class VAEConfig:
    """Architecture and training budget of the pocket VAE.

    Attributes:
        block_out_channels: channels per resolution (4 blocks: 8x down like FLUX.2).
        layers_per_block: resnet layers per block.
        norm_num_groups: group-norm groups.
        latent_channels: latent channels (32 as FLUX.2: 128 after the 2x2 patchify).
        crop: side of the random training crops.
        batch_size: crops per step.
        lr: Adam learning rate (cosine decay to 10 % over the budget).
        kl_weight: weight of the per-element KL term.
        minutes: wall-clock cap (0: none).
        max_steps: step budget; training stops at whichever comes first.
        seed: initialisation and crop seed.
    """

    block_out_channels: tuple[int, ...] = (32, 64, 64, 64)
    layers_per_block: int = 1
    norm_num_groups: int = 8
    latent_channels: int = 32
    crop: int = 32
    batch_size: int = 32
    lr: float = 1e-3
    kl_weight: float = 1e-4
    minutes: float = 14.0
    max_steps: int | None = 2500
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"VAEConfig.max_steps must be positive or None (no step budget), got {self.max_steps}")
        if self.minutes <= 0 and not self.max_steps:
            raise ValueError("VAEConfig: give a step budget (max_steps) or a positive wall-clock cap (minutes)")
        if self.crop % 16:
            raise ValueError(f"VAEConfig.crop must be a multiple of 16, got {self.crop}")
        if any(c % self.norm_num_groups for c in self.block_out_channels):
            raise ValueError(f"VAEConfig: every block width must be divisible by norm_num_groups={self.norm_num_groups}")


def make_vae(cfg: VAEConfig, sample_size: int = 64) -> AutoencoderKLFlux2:
    """A freshly initialised ``AutoencoderKLFlux2`` of ``cfg``'s size.

    Examples:
        >>> vae = make_vae(VAEConfig())
        >>> round(sum(p.numel() for p in vae.parameters()) / 1e6, 2)
        1.3
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return AutoencoderKLFlux2(
            block_out_channels=tuple(cfg.block_out_channels),
            layers_per_block=cfg.layers_per_block,
            norm_num_groups=cfg.norm_num_groups,
            latent_channels=cfg.latent_channels,
            sample_size=sample_size,
        )


def _signed(images: Tensor) -> Tensor:
    return images.float().div(127.5).sub(1.0)


def _random_crops(images: Tensor, size: int, n: int, g: torch.Generator) -> Tensor:
    idx = torch.randint(len(images), (n,), generator=g)
    h, w = images.shape[-2:]
    ys = torch.randint(h - size + 1, (n,), generator=g)
    xs = torch.randint(w - size + 1, (n,), generator=g)
    return torch.stack([images[i, :, y : y + size, x : x + size] for i, y, x in zip(idx.tolist(), ys.tolist(), xs.tolist())])


@torch.no_grad()
def reconstruction_psnr(vae: AutoencoderKLFlux2, images: Tensor, batch_size: int = 32) -> float:
    """PSNR (dB, pixels in [0, 1]) of posterior-mode reconstructions of whole ``uint8`` images."""
    was_training = vae.training
    vae.eval()
    se, count = 0.0, 0
    for start in range(0, len(images), batch_size):
        x = _signed(images[start : start + batch_size])
        rec = vae.decode(vae.encode(x).latent_dist.mode()).sample.clamp(-1, 1)
        se += float(((rec - x) / 2).pow(2).sum())
        count += x.numel()
    vae.train(was_training)
    return 10 * math.log10(1.0 / max(se / count, 1e-12))


def mean_image_psnr(train: Tensor, held_out: Tensor) -> float:
    """PSNR of predicting every held-out image by the training mean image (a floor to beat)."""
    mean = train.float().mean(0, keepdim=True) / 255
    mse = float((held_out.float() / 255 - mean).pow(2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def train_vae(
    vae: AutoencoderKLFlux2,
    train_images: Tensor,
    held_out_images: Tensor,
    cfg: VAEConfig,
    *,
    eval_every: int = 200,
    progress: bool = True,
) -> dict:
    """Train ``vae`` in place on ``uint8 [N, 3, H, W]`` images; returns metrics and history.

    Stops at ``cfg.minutes`` of wall-clock time or ``cfg.max_steps`` steps. The
    returned dict has ``steps``, ``seconds``, ``psnr_held_out`` (final),
    ``psnr_mean_image`` (baseline), ``psnr_initial`` and ``history``
    (``[{step, seconds, loss, mse, kl, psnr_held_out?}]``).
    """
    if len(train_images) == 0 or len(held_out_images) == 0:
        raise ValueError("train_vae: need at least one training and one held-out image")
    g = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.lr)
    psnr0 = reconstruction_psnr(vae, held_out_images)
    history: list[dict] = []
    vae.train()
    budget = Budget(cfg.minutes, cfg.max_steps)
    step = 0
    bar = progress_bar(total=cfg.max_steps, desc="[pocket] vae", unit="step", disable=not progress, dynamic_ncols=True,
               mininterval=5.0)
    while True:
        frac = budget.progress(step)
        if frac is None:
            break
        for group in opt.param_groups:
            group["lr"] = cosine_to_tenth(cfg.lr, frac)
        x = _signed(_random_crops(train_images, cfg.crop, cfg.batch_size, g))
        posterior = vae.encode(x).latent_dist
        z = posterior.mean + posterior.std * torch.randn(posterior.mean.shape, generator=g)
        rec = vae.decode(z).sample
        mse = F.mse_loss(rec, x)
        kl = posterior.kl().mean() / posterior.mean[0].numel()
        loss = mse + cfg.kl_weight * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        entry = {"step": step, "seconds": round(budget.elapsed(), 1), "loss": loss.item(), "mse": mse.item(),
                 "kl": kl.item()}
        if step % eval_every == 0:
            entry["psnr_held_out"] = reconstruction_psnr(vae, held_out_images)
            bar.set_postfix_str(f"held-out PSNR {entry['psnr_held_out']:.1f} dB", refresh=False)
        history.append(entry)
        bar.update(1)
    bar.close()
    vae.eval()
    return {
        "steps": step,
        "seconds": round(budget.elapsed(), 1),
        "psnr_initial": psnr0,
        "psnr_held_out": reconstruction_psnr(vae, held_out_images),
        "psnr_mean_image": mean_image_psnr(train_images, held_out_images),
        "history": history,
    }


@torch.no_grad()
def set_latent_stats(vae: AutoencoderKLFlux2, images: Tensor, batch_size: int = 64) -> tuple[Tensor, Tensor]:
    """Set ``vae.bn``'s running mean / variance from the patchified latents of ``images``.

    These are the statistics the FLUX.2 pipeline (and
    :class:`~nowwam.modules.encoders.Flux2LatentEncoder`) normalises latents
    with, so after this call encoded data is zero-mean, unit-variance per
    channel. Returns ``(mean, var)``.

    Examples:
        >>> vae = make_vae(VAEConfig(block_out_channels=(8, 8, 8, 8)))
        >>> mean, var = set_latent_stats(vae, torch.randint(0, 256, (4, 3, 32, 64), dtype=torch.uint8))
        >>> bool(torch.equal(vae.bn.running_mean, mean)), mean.shape
        (True, torch.Size([128]))
    """
    if len(images) == 0:
        raise ValueError("set_latent_stats: no images")
    vae.eval()
    total = total_sq = None
    count = 0
    for start in range(0, len(images), batch_size):
        z = Flux2LatentEncoder.patchify(vae.encode(_signed(images[start : start + batch_size])).latent_dist.mode())
        z = z.double()
        s, sq = z.sum((0, 2, 3)), z.pow(2).sum((0, 2, 3))
        total = s if total is None else total + s
        total_sq = sq if total_sq is None else total_sq + sq
        count += z.shape[0] * z.shape[2] * z.shape[3]
    mean = total / count
    var = (total_sq / count - mean.pow(2)).clamp_min(0.0)
    if not (torch.isfinite(mean).all() and torch.isfinite(var).all()):
        raise ValueError("set_latent_stats: non-finite latent statistics (did VAE training diverge?)")
    vae.bn.running_mean.copy_(mean.float())
    vae.bn.running_var.copy_(var.float())
    vae.bn.num_batches_tracked.fill_(len(range(0, len(images), batch_size)))
    return vae.bn.running_mean.clone(), vae.bn.running_var.clone()


@torch.no_grad()
def save_reconstructions(vae: AutoencoderKLFlux2, images: Tensor, path, n: int = 8) -> None:
    """PNG of ``n`` held-out frames (left) next to their reconstructions (right)."""
    from PIL import Image

    x = _signed(images[:n])
    rec = vae.decode(vae.encode(x).latent_dist.mode()).sample.clamp(-1, 1)
    rows = torch.cat([x, rec], dim=-1)  # [n, 3, H, 4S]
    grid = torch.cat(list(rows), dim=-2)  # [3, n*H, 4S]
    arr = ((grid + 1) * 127.5).round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
    Image.fromarray(arr).resize((arr.shape[1] * 2, arr.shape[0] * 2), Image.NEAREST).save(path)
