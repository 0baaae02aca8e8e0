"""Pretrain the pocket stack: a tiny FLUX.2-shaped VAE + text-to-image DiT, offline, on CPU.

NowWAM adapts a *pretrained* generative image model. FLUX.2-klein cannot be
downloaded offline, so this builds a pocket-sized one from LIBERO renders:

1. renders frames of every task of the four LIBERO suites (plus libero_90 tasks),
   from several init states with scripted and random arm motion, both cameras,
   captioned with the task's instruction (two simulator processes; cached);
2. trains an ``AutoencoderKLFlux2`` (reconstruction + KL) and sets its latent
   normalisation from the data; reports held-out PSNR, saves ``reconstructions.png``;
3. trains a ``Flux2Transformer2DModel`` (the tutorial backbone's size) as a
   rectified-flow text-to-image model on the VAE latents, conditioned on the
   frozen tiny text encoder; saves ``samples.png``;
4. writes the result with ``Flux2KleinPipeline.save_pretrained`` to
   ``<cache>/pocket/stack`` (transformer/, vae/, text_encoder/, tokenizer/, scheduler/).

A built stack ships with the repository (``nowwam/pocket/shipped``, see
:mod:`nowwam.pocket.shipped`) and ``tutorials/train_libero.py`` adapts it by
default (the same ``from_pretrained`` code as for the real klein). Adapt the one
built here with::

    python tutorials/train_libero.py --pocket ~/.cache/nowwam/pocket/stack

and replace the shipped one (float16 weights, held-out frames, manifest) with
``--ship``; the command that built the committed one is in its ``pocket.json``.

The training stages stop at a step budget (``--vae-steps 2500``,
``--dit-steps 4000``) or at a wall-clock cap (``--vae-minutes 14``,
``--dit-minutes 10``), whichever comes first; the script warns when the cap cut a
stage short (a slow or busy machine gives a weaker stack). Rendering (85 tasks x
48 two-camera frames by default) is fixed-size and is the part that grows on a busy machine -- shrink it with
``--libero90-stride``, ``--episodes-per-task`` or ``--frames-per-episode``. Every
finished stage (and every rendered task) is cached and reused on the next run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from nowwam.pocket.build import PocketConfig, build_pocket, default_stack_dir
from nowwam.pocket.captions import PRETRAIN_SUITES
from nowwam.pocket.data import RenderConfig
from nowwam.pocket.shipped import SHIPPED_DIR, ship_stack
from nowwam.pocket.t2i import T2IConfig
from nowwam.pocket.vae import VAEConfig

_REPO = Path(__file__).resolve().parents[1]
DEFAULT_CACHE = Path(os.environ.get("NOWWAM_CACHE", Path.home() / ".cache" / "nowwam"))
#: libero_90 tasks rendered by default: every second one (45 tasks, all its scene types), to fit the time budget.
DEFAULT_LIBERO90_STRIDE = 2


def _positive(kind):
    def parse(text: str):
        value = kind(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value
    return parse


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", default=str(DEFAULT_CACHE), help="cache root (the stack goes to CACHE/pocket/stack)")
    p.add_argument("--out", help="write the stack here instead of CACHE/pocket/stack")
    d = p.add_argument_group("pretraining frames")
    d.add_argument("--suites", nargs="+", default=list(PRETRAIN_SUITES), choices=list(PRETRAIN_SUITES))
    d.add_argument("--libero90-stride", type=_positive(int), default=DEFAULT_LIBERO90_STRIDE,
                   help="render every k-th libero_90 task (1: all 90)")
    d.add_argument("--task-ids", type=int, nargs="+", help="only these task ids in every suite (quick runs)")
    d.add_argument("--episodes-per-task", type=_positive(int), default=6, help="init states visited per task")
    d.add_argument("--frames-per-episode", type=_positive(int), default=8)
    d.add_argument("--steps-between-frames", type=_positive(int), default=12)
    d.add_argument("--image-size", type=_positive(int), default=64, help="camera side (the tutorial's default)")
    d.add_argument("--workers", type=int, default=2, help="simulator processes (0: in this process)")
    t = p.add_argument_group("training budgets")
    t.add_argument("--vae-steps", type=_positive(int), default=VAEConfig.max_steps, help="VAE step budget")
    t.add_argument("--vae-minutes", type=float, default=VAEConfig.minutes,
                   help="VAE wall-clock cap (0: none); the stage stops at whichever comes first")
    t.add_argument("--dit-steps", type=_positive(int), default=T2IConfig.max_steps, help="DiT step budget")
    t.add_argument("--dit-minutes", type=float, default=T2IConfig.minutes, help="DiT wall-clock cap (0: none)")
    t.add_argument("--threads", type=_positive(int), default=None,
                   help="torch CPU threads (default: torch's, all cores); on a machine shared with other jobs use 1 "
                        "(two threads per job on 2 shared cores were ~10x slower per step)")
    t.add_argument("--seed", type=int, default=0)
    p.add_argument("--ship", nargs="?", const=str(SHIPPED_DIR), default=None, metavar="DIR",
                   help=f"also write the compact shipped copy (default DIR: {SHIPPED_DIR.relative_to(_REPO)})")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.image_size % 16:
        p.error(f"--image-size must be a multiple of 16, got {args.image_size}")
    return args


def make_config(args: argparse.Namespace) -> PocketConfig:
    """The :class:`PocketConfig` of the command line."""
    render = RenderConfig(suites=tuple(args.suites), task_ids=tuple(args.task_ids) if args.task_ids else None,
                          libero90_stride=args.libero90_stride, episodes_per_task=args.episodes_per_task,
                          frames_per_episode=args.frames_per_episode, steps_between_frames=args.steps_between_frames,
                          image_size=args.image_size, seed=args.seed)
    return PocketConfig(
        render=render,
        vae=VAEConfig(minutes=args.vae_minutes, max_steps=args.vae_steps, seed=args.seed),
        t2i=T2IConfig(minutes=args.dit_minutes, max_steps=args.dit_steps, seed=args.seed),
    )


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = make_config(args)
    t0 = time.perf_counter()
    out = build_pocket(cfg, args.cache, out=args.out, workers=args.workers, progress=not args.quiet)
    meta = json.loads((out / "pocket.json").read_text())
    print(f"[pocket] done in {time.perf_counter() - t0:.0f} s: {out}")
    print(f"[pocket]   VAE held-out PSNR {meta['vae']['psnr_held_out']:.2f} dB "
          f"(random init {meta['vae']['psnr_initial']:.2f}, mean image {meta['vae']['psnr_mean_image']:.2f})")
    print(f"[pocket]   DiT held-out flow loss {meta['dit']['held_out_loss_initial']:.4f} -> "
          f"{meta['dit']['held_out_loss_best']:.4f}")
    print(f"[pocket]   images: {out / 'reconstructions.png'}, {out / 'samples.png'}")
    print(f"[pocket]   DiT caption use: held-out loss {meta['dit']['held_out_loss_captioned']:.4f} with the "
          f"caption, {meta['dit']['held_out_loss_null']:.4f} with the empty one, "
          f"{meta['dit']['held_out_loss_wrong_caption']:.4f} with another task's")
    if args.ship:
        from nowwam.pocket.data import load_frames, render_frames

        frames = load_frames(render_frames(cfg.render, Path(args.cache) / "pocket", workers=args.workers,
                                           progress=False))  # cached: no rendering
        _, held_idx = frames.split(cfg.held_out)
        command = "python tutorials/pretrain_pocket.py " + " ".join(sys.argv[1:] if argv is None else argv)
        shipped = ship_stack(out, args.ship, frames, held_idx, command=command.strip())
        m = json.loads((shipped / "pocket.json").read_text())
        print(f"[pocket] shipped copy {shipped} ({m['shipped_bytes'] / 1e6:.2f} MB of weights): "
              f"{m['shipped_metrics']}")
    print(f"[pocket] adapt it with: python tutorials/train_libero.py --pocket {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
