"""Do the pocket DiT's samples follow their caption? Samples of two scenes, side by side with real frames.

For each of two captions (default: libero_object's alphabet-soup and ketchup tasks)
it draws ``--samples`` text-to-image samples with and without classifier-free
guidance, decodes them with the stack's VAE, and asks which of the two scenes'
mean real frame each sample is nearer to (pixel MSE). A prior that knows its
scenes puts the samples of each caption nearer to its own scene; one that learnt
only the suites' mean colour scores about 50 %. It writes the figure (one row per
caption and guidance: a real frame, then the samples) and prints the table::

    python scripts/pocket_caption_check.py --stack nowwam/pocket/shipped --out docs/img/pocket_caption_check.jpg

The real frames are read from the build's rendered frame set (``--frames``; the
newest under ``~/.cache/nowwam/pocket`` by default).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_CAPTIONS = ("pick up the alphabet soup and place it in the basket",
                    "pick up the ketchup and place it in the basket")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--stack", default="nowwam/pocket/shipped")
    p.add_argument("--frames", help="a rendered frame set (frames_<id>); default: the newest in the cache")
    p.add_argument("--captions", nargs=2, default=list(DEFAULT_CAPTIONS))
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--guidance", type=float, nargs="+", default=[1.0, 3.0])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--out", default="pocket_caption_check.jpg")
    args = p.parse_args(argv)

    from PIL import Image

    from nowwam.modules.backbones import Flux2Backbone
    from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder
    from nowwam.pocket.data import load_frames
    from nowwam.pocket.t2i import sample_latents

    stack = Path(args.stack)
    meta = json.loads((stack / "pocket.json").read_text())
    frames_dir = Path(args.frames) if args.frames else max(
        (Path.home() / ".cache" / "nowwam" / "pocket").glob("frames_*"), key=lambda d: d.stat().st_mtime)
    frames = load_frames(frames_dir)
    ids = []
    for caption in args.captions:
        if caption not in frames.instructions:
            raise SystemExit(f"caption {caption!r} is not one of the frame set's {len(frames.instructions)} tasks")
        ids.append(frames.instructions.index(caption))
    real = [frames.images[frames.task_index == k].float().div(127.5).sub(1) for k in ids]
    means = torch.stack([r.mean(0) for r in real])

    image_enc = Flux2LatentEncoder.from_pretrained(stack)
    backbone = Flux2Backbone.from_pretrained(stack, state_dim=None).eval()
    text_enc = Qwen3TextEncoder.from_pretrained(stack, hidden_layers=tuple(meta["text_hidden_layers"]),
                                                max_length=meta["text_max_length"])
    null_text, null_mask = text_enc.encode([""])
    h, w = frames.images.shape[-2:]
    shape = image_enc.latent_shape(h, w)
    rows, table = [], []
    for guidance in args.guidance:
        for j, caption in enumerate(args.captions):
            text, mask = text_enc.encode([caption] * args.samples)
            z = sample_latents(backbone, text, mask, shape, steps=args.steps, guidance_scale=guidance,
                               null_text=null_text, null_mask=null_mask,
                               generator=torch.Generator().manual_seed(j))
            with torch.no_grad():
                fake = image_enc.decode(z).clamp(-1, 1)
            dist = ((fake[:, None] - means[None]) ** 2).mean(dim=(2, 3, 4))  # [samples, 2]
            nearer_own = float((dist.argmin(1) == j).float().mean())
            table.append({"guidance": guidance, "caption": caption, "nearer_own_scene": nearer_own,
                          "mse_own": float(dist[:, j].mean()), "mse_other": float(dist[:, 1 - j].mean())})
            sep = torch.ones(3, h, 4)
            row = [real[j][0], sep] + [t for f in fake[:4] for t in (f, sep)]
            rows.append(torch.cat(row, dim=-1))
    grid = torch.cat([torch.cat([r, torch.ones(3, 4, r.shape[-1])], dim=-2) for r in rows], dim=-2)
    arr = ((grid + 1) * 127.5).round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
    Image.fromarray(arr).resize((arr.shape[1] * 2, arr.shape[0] * 2), Image.NEAREST).save(args.out, quality=92)
    print("| guidance | caption | samples nearer their own scene | MSE to own scene mean | to the other's |")
    print("|---|---|---|---|---|")
    for r in table:
        print(f"| {r['guidance']:g} | {r['caption']} | {r['nearer_own_scene']:.0%} | {r['mse_own']:.4f} | "
              f"{r['mse_other']:.4f} |")
    print(f"figure: {args.out} (rows: guidance {args.guidance}, captions in order; a real frame, then 4 samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
