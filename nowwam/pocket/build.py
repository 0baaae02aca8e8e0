"""Build the pocket stack: frames -> VAE -> text-to-image DiT -> a FLUX.2 klein pipeline folder.

Every stage is cached under ``<cache>/pocket`` in a folder named by the hash of
everything it depends on (the frame set's render config; the VAE's config and
frames; the DiT's config, VAE and text encoder), and a stage's ``report.json`` is
written last, so a finished stage is reused and an interrupted one redone.
The result is written with ``Flux2KleinPipeline.save_pretrained``::

    <cache>/pocket/stack/
        model_index.json  scheduler/  transformer/  vae/  text_encoder/  tokenizer/
        pocket.json              # fingerprint, text settings, metrics
        reconstructions.png      # held-out frames | VAE reconstructions
        samples.png              # real frame | DiT samples, one row per instruction

and is loaded with the same calls as the real klein: ``Flux2Backbone.from_pretrained``,
``Flux2LatentEncoder.from_pretrained``, ``Qwen3TextEncoder.from_pretrained``
(``tutorials/train_libero.py --pretrained/--vae/--text-encoder``), or
``Flux2KleinPipeline.from_pretrained``.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch

from nowwam.pocket.data import PocketFrames, RenderConfig, load_frames, render_frames
from nowwam.pocket.t2i import T2IConfig
from nowwam.pocket.vae import VAEConfig
from nowwam.progress import shown

__all__ = ["PocketConfig", "TINY_TEXT", "BUILD_COMMAND", "build_pocket", "default_stack_dir", "find_pocket_stack",
           "read_pocket_meta", "pocket_weights_tag"]

_log = logging.getLogger(__name__)
_FORMAT = 1
_META = "pocket.json"
#: The frozen tiny text encoder the pocket DiT is conditioned on (the tutorial's tiny one). A context of 48
#: tokens keeps all 1,885 LIBERO / LIBERO-Plus prompts apart (the longest is 70 tokens; at 32, 49 of them were
#: cut to the same prefix as another; tests/pocket/test_vocab.py).
TINY_TEXT = {"hidden_size": 16, "head_dim": 8, "max_length": 48, "hidden_layers": (1, 2, 3), "seed": 0}
#: The command that builds the stack at its default location.
BUILD_COMMAND = "python tutorials/pretrain_pocket.py"
#: Instructions shown in ``samples.png`` (one per suite when present).
_SAMPLE_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=list).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class PocketConfig:
    """Everything the pocket stack is built from."""

    render: RenderConfig = field(default_factory=RenderConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    t2i: T2IConfig = field(default_factory=T2IConfig)
    held_out: float = 0.1

    def stage_ids(self) -> dict[str, str]:
        frames = self.render.fingerprint()
        vae = _hash({"format": _FORMAT, "frames": frames, "vae": asdict(self.vae), "held_out": self.held_out})
        dit = _hash({"format": _FORMAT, "vae": vae, "t2i": asdict(self.t2i), "text": TINY_TEXT,
                     "vocab": _tokenizer_id()})
        return {"frames": frames, "vae": vae, "dit": dit}


def _tokenizer_id() -> str:
    from nowwam.modules.encoders.text import build_tiny_tokenizer

    return build_tiny_tokenizer().name_or_path


def default_stack_dir(cache: str | os.PathLike) -> Path:
    """Where the stack is built and where the tutorial looks for it: ``<cache>/pocket/stack``."""
    return Path(cache) / "pocket" / "stack"


def read_pocket_meta(folder: str | os.PathLike) -> dict | None:
    """``pocket.json`` of a pocket stack folder, or None if it is not one."""
    path = Path(folder) / _META
    return json.loads(path.read_text()) if path.is_file() else None


def find_pocket_stack(cache: str | os.PathLike) -> tuple[Path, dict] | None:
    """``(folder, meta)`` of a complete pocket stack at the default location, else None."""
    folder = default_stack_dir(cache)
    meta = read_pocket_meta(folder)
    if meta is None or not all((folder / sub).is_dir() for sub in ("transformer", "vae", "text_encoder", "tokenizer")):
        return None
    return folder, meta


def pocket_weights_tag(folder: str | os.PathLike | None) -> str:
    """``"@<hash>"`` naming the VAE weights of a pocket stack (``""`` for anything else).

    Cache keys built from a VAE path use it, so rebuilding the stack in the same
    folder invalidates latents encoded with the old VAE.
    """
    meta = read_pocket_meta(folder) if folder else None
    return f"@{meta['vae_sha256'][:12]}" if meta and meta.get("vae_sha256") else ""


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=list))
    os.replace(tmp, path)


def _text_encoder():
    from nowwam.modules.encoders import Qwen3TextEncoder

    kw = dict(TINY_TEXT)
    return Qwen3TextEncoder.tiny(hidden_layers=tuple(kw.pop("hidden_layers")), **kw)


def _warn_if_cut_short(stage: str, steps: int, budget: VAEConfig | T2IConfig, flag: str, log) -> None:
    # the wall-clock cap only bounds a slow machine's wait; hitting it means a weaker stack than the step
    # budget was chosen for, so say so
    if budget.max_steps and steps < budget.max_steps:
        log(f"warning: the {stage} stopped at its {budget.minutes:g}-minute cap after {steps} of "
            f"{budget.max_steps} "
            f"steps (a slow or busy machine); the stack is weaker than the default one. Rerun with a larger "
            f"{flag} for the full budget (the stages before it are reused).")


# -- stages -------------------------------------------------------------------------
def _vae_stage(cfg: PocketConfig, frames: PocketFrames, folder: Path, log, progress: bool):
    from diffusers import AutoencoderKLFlux2

    from nowwam.pocket.vae import make_vae, save_reconstructions, set_latent_stats, train_vae

    train_idx, held_idx = frames.split(cfg.held_out)
    report_path = folder / "report.json"
    if report_path.exists():
        report = json.loads(report_path.read_text())
        log(f"reusing the VAE in {folder} (held-out PSNR {report['psnr_held_out']:.1f} dB)")
        return AutoencoderKLFlux2.from_pretrained(folder / "vae").eval(), report
    folder.mkdir(parents=True, exist_ok=True)
    vae = make_vae(cfg.vae, sample_size=cfg.render.image_size)
    n_params = sum(p.numel() for p in vae.parameters())
    log(f"training the VAE ({n_params / 1e6:.2f} M parameters, {len(train_idx)} train / {len(held_idx)} "
        f"held-out frames, budget {cfg.vae.minutes:g} min)")
    report = train_vae(vae, frames.images[train_idx], frames.images[held_idx], cfg.vae, progress=progress)
    mean, var = set_latent_stats(vae, frames.images[train_idx])  # from the data, never the random init
    report.update(parameters=n_params, latent_mean_abs=float(mean.abs().mean()), latent_var_mean=float(var.mean()))
    vae.save_pretrained(folder / "vae")
    save_reconstructions(vae, frames.images[held_idx[torch.randperm(len(held_idx), generator=torch.Generator()
                                                                    .manual_seed(0))]], folder / "reconstructions.png")
    _write_json(report_path, report)
    log(f"VAE: held-out PSNR {report['psnr_held_out']:.2f} dB after {report['steps']} steps "
        f"({report['seconds']:.0f} s); random init {report['psnr_initial']:.2f} dB, mean image "
        f"{report['psnr_mean_image']:.2f} dB")
    _warn_if_cut_short("VAE", report["steps"], cfg.vae, "--vae-minutes", log)
    return vae, report


def _sample_grid(backbone, image_enc, text_enc, frames: PocketFrames, held_idx, path: Path, steps: int,
                 per_row: int = 4, guidance_scale: float = 1.0) -> list[str]:
    from PIL import Image

    from nowwam.pocket.t2i import sample_latents

    rows, chosen = [], []
    for suite in _SAMPLE_SUITES:
        k = next((i for i, (s, _) in enumerate(frames.tasks) if s == suite), None)
        if k is not None:
            chosen.append(k)
    chosen = chosen or [0]
    g = torch.Generator().manual_seed(0)
    h, w = frames.images.shape[-2:]
    shape = image_enc.latent_shape(h, w)
    null_text, null_mask = text_enc.encode([""])
    for k in chosen:
        text, mask = text_enc.encode([frames.instructions[k]] * per_row)
        z = sample_latents(backbone, text, mask, shape, steps=steps, generator=g, guidance_scale=guidance_scale,
                           null_text=null_text, null_mask=null_mask)
        fake = image_enc.decode(z).clamp(-1, 1)
        pool = held_idx[frames.task_index[held_idx] == k]
        pool = pool if len(pool) else (frames.task_index == k).nonzero().flatten()
        real = frames.images[pool[0]].float().div(127.5).sub(1)[None]
        sep = torch.ones(1, 3, h, 4)
        row = torch.cat([real, sep] + [torch.cat([f[None], sep], -1) for f in fake], dim=-1)[0]
        rows.append(row)
    grid = torch.cat([torch.cat([r, torch.ones(3, 4, r.shape[-1])], -2) for r in rows], -2)
    arr = ((grid + 1) * 127.5).round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
    Image.fromarray(arr).resize((arr.shape[1] * 2, arr.shape[0] * 2), Image.NEAREST).save(path)
    return [frames.instructions[k] for k in chosen]


def _dit_stage(cfg: PocketConfig, frames: PocketFrames, vae, text_enc, folder: Path, log, progress: bool):
    from diffusers import Flux2Transformer2DModel

    from nowwam.modules.backbones import Flux2Backbone
    from nowwam.modules.encoders import Flux2LatentEncoder
    from nowwam.pocket.t2i import make_transformer, train_t2i

    _, held_idx = frames.split(cfg.held_out)
    image_enc = Flux2LatentEncoder(vae)
    report_path = folder / "report.json"
    if report_path.exists():
        report = json.loads(report_path.read_text())
        log(f"reusing the DiT in {folder} (best held-out loss {report['held_out_loss_best']:.4f})")
        return Flux2Transformer2DModel.from_pretrained(folder / "transformer").eval(), report
    folder.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        latents = torch.cat([image_enc.encode(frames.images[i : i + 64].float().div(127.5).sub(1))
                             for i in range(0, len(frames), 64)])
    text, mask = text_enc.encode(frames.instructions)
    null_text, null_mask = text_enc.encode([""])  # the classifier-free guidance caption
    transformer = make_transformer(cfg.t2i, in_channels=image_enc.out_channels, text_dim=text_enc.embed_dim)
    backbone = Flux2Backbone(transformer, state_dim=None)
    n_params = sum(p.numel() for p in transformer.parameters())
    log(f"training the DiT ({n_params / 1e6:.2f} M parameters) on {len(latents)} latents "
        f"{tuple(latents.shape[1:])}, {len(frames.instructions)} captions, budget {cfg.t2i.minutes:g} min")
    report = train_t2i(backbone, latents, frames.task_index, text, mask, held_idx, cfg.t2i, null_text=null_text,
                       null_mask=null_mask, progress=progress)
    report["parameters"] = n_params
    report.update(caption_use(backbone, latents[held_idx], frames.task_index[held_idx], text, mask, null_text,
                              null_mask, seed=cfg.t2i.seed + 1))
    report["sampled_instructions"] = _sample_grid(backbone, image_enc, text_enc, frames, held_idx,
                                                  folder / "samples.png", cfg.t2i.sample_steps,
                                                  guidance_scale=cfg.t2i.guidance_scale)
    backbone.transformer.save_pretrained(folder / "transformer")
    _write_json(report_path, report)
    log(f"DiT: held-out flow loss {report['held_out_loss_initial']:.4f} -> {report['held_out_loss_best']:.4f} "
        f"(best at step {report['best_step']} of {report['steps']}, {report['seconds']:.0f} s); with the empty "
        f"caption {report['held_out_loss_null']:.4f}, with another task's {report['held_out_loss_wrong_caption']:.4f}")
    _warn_if_cut_short("DiT", report["steps"], cfg.t2i, "--dit-minutes", log)
    return transformer, report


def caption_use(backbone, z, task, text, mask, null_text, null_mask, seed: int) -> dict[str, float]:
    """Held-out flow loss with each frame's caption, the empty one, and another task's (same noise).

    A prior that uses its caption scores lower with the right one than with either other.
    """
    from nowwam.pocket.t2i import flow_loss
    from nowwam.modules.flow import logit_normal_sigma

    g = torch.Generator().manual_seed(seed)
    sigma, noise = logit_normal_sigma(len(z), generator=g), torch.randn(z.shape, generator=g)
    cases = [("held_out_loss_captioned", text[task], mask[task]),
             ("held_out_loss_null", null_text.expand(len(z), -1, -1), null_mask.expand(len(z), -1))]
    if len(text) > 1:
        wrong = (task + 1 + torch.randint(len(text) - 1, task.shape, generator=g)) % len(text)  # never its own
        cases.append(("held_out_loss_wrong_caption", text[wrong], mask[wrong]))
    out = {"held_out_loss_wrong_caption": float("nan")}
    with torch.no_grad():
        for name, t, m in cases:
            total = 0.0
            for i in range(0, len(z), 256):
                sl = slice(i, i + 256)
                total += float(flow_loss(backbone, z[sl], t[sl], m[sl], sigma[sl], noise[sl])) * len(z[sl])
            out[name] = total / len(z)
    return out


def save_stack(folder: Path, vae, transformer, text_enc, meta: dict, pngs: dict[str, Path] | None = None) -> None:
    """Write a ``Flux2KleinPipeline`` folder (+ ``pocket.json``) at ``folder``, replacing it atomically."""
    from diffusers import FlowMatchEulerDiscreteScheduler, Flux2KleinPipeline
    from transformers import Qwen3ForCausalLM

    lm = Qwen3ForCausalLM(text_enc.model.config)
    lm.model = text_enc.model  # the LM head is tied to the embeddings, as in Qwen3-4B
    lm.tie_weights()
    pipe = Flux2KleinPipeline(scheduler=FlowMatchEulerDiscreteScheduler(shift=1.0), vae=vae, text_encoder=lm.eval(),
                              tokenizer=text_enc.tokenizer, transformer=transformer)
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    pipe.save_pretrained(tmp)
    vae_files = sorted((tmp / "vae").glob("*.safetensors"))
    meta = dict(meta, vae_sha256=_file_sha256(vae_files[0]) if vae_files else "")
    _write_json(tmp / _META, meta)
    for name, src in (pngs or {}).items():
        if Path(src).exists():
            shutil.copy(src, tmp / name)
    old = folder.with_name(folder.name + ".old")
    if folder.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(folder, old)
    os.replace(tmp, folder)
    if old.exists():
        shutil.rmtree(old)


def _log_line(line: str) -> None:
    (_log.warning if line.startswith("warning: ") else _log.info)(line)


def build_pocket(cfg: PocketConfig, cache: str | os.PathLike, *, out: str | os.PathLike | None = None,
                 workers: int = 2, progress: bool = True, log: Callable[[str], None] | None = None) -> Path:
    """Build (or reuse) the pocket stack of ``cfg``; returns the pipeline folder.

    Args:
        cfg: what to build.
        cache: cache root (``<cache>/pocket`` holds the stages).
        out: where to write the stack. Defaults to :func:`default_stack_dir`.
        workers: simulator processes for rendering.
        progress: tqdm bars.
        log: where progress lines go (default: this module's logger, shown on stdout with a
            ``[pocket]`` prefix when the program configured no logging: :func:`nowwam.progress.shown`).
    """
    if log is None:
        with shown(_log, fmt="[pocket] %(message)s"):
            return build_pocket(cfg, cache, out=out, workers=workers, progress=progress, log=_log_line)
    t0 = time.perf_counter()
    root = Path(cache) / "pocket"
    out = Path(out) if out is not None else default_stack_dir(cache)
    ids = cfg.stage_ids()
    fingerprint = _hash(ids)
    meta = read_pocket_meta(out)
    if meta is not None and meta.get("fingerprint") == fingerprint:
        log(f"stack in {out} is up to date (fingerprint {fingerprint})")
        return out
    log(f"rendering pretraining frames ({len(cfg.render.suites)} suites, {cfg.render.episodes_per_task} "
        f"init states x {cfg.render.frames_per_episode} frames per task, {workers} workers)")
    t = time.perf_counter()
    frames_dir = render_frames(cfg.render, root, workers=workers, progress=progress)
    frames = load_frames(frames_dir)
    render_s = time.perf_counter() - t
    log(f"{len(frames)} two-camera frames of {len(frames.instructions)} tasks in {frames_dir} "
        f"({render_s:.0f} s)")
    vae_dir, dit_dir = root / f"vae_{ids['vae']}", root / f"dit_{ids['dit']}"
    vae, vae_report = _vae_stage(cfg, frames, vae_dir, log, progress)
    text_enc = _text_encoder()
    transformer, dit_report = _dit_stage(cfg, frames, vae, text_enc, dit_dir, log, progress)
    meta = {
        "format": _FORMAT,
        "fingerprint": fingerprint,
        "stages": ids,
        "image_size": cfg.render.image_size,
        "text_hidden_layers": list(TINY_TEXT["hidden_layers"]),
        "text_max_length": TINY_TEXT["max_length"],
        "frames": len(frames),
        "tasks": len(frames.instructions),
        "vae": {k: v for k, v in vae_report.items() if k != "history"},
        "dit": {k: v for k, v in dit_report.items() if k != "history"},
        "config": {"render": asdict(cfg.render), "vae": asdict(cfg.vae), "t2i": asdict(cfg.t2i)},
        "build_seconds_this_run": round(time.perf_counter() - t0, 1),
    }
    save_stack(out, vae, transformer, text_enc, meta,
               {"reconstructions.png": vae_dir / "reconstructions.png", "samples.png": dit_dir / "samples.png"})
    log(f"stack written to {out} ({time.perf_counter() - t0:.0f} s this run)")
    return out
