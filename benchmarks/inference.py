"""Latency of one action chunk: breakdown, K/V reuse, eager vs compiled, fp32 vs bf16.

Three tables, each measured side by side in one process (median after warm-up):

1. **breakdown** at batch 1 and at an evaluation batch: text encode (Qwen3,
   first call; the encoder caches per instruction, so in an episode it runs
   once), VAE encode of the two side-by-side cameras, backbone (one clean pass
   that records every layer's K/V), expert (the head's steps over the cached
   K/V), and the whole chunk (``NowWAM.act``).
2. **K/V reuse**: the backbone runs once per chunk and every flow step of the
   expert reads its K/V, against re-running the backbone at every flow step;
   regression (1 step), flow 4 and 10 steps.
3. **eager vs compiled**: :meth:`NowWAMActor.compile` (``fullgraph=True``)
   against eager, per chunk; with ``--bf16`` also bf16 autocast (GPU).

Weights are random (nothing is downloaded). The text encoder and VAE are the
tiny test configs at ``--shape tiny`` and, at the larger shapes, the real
VAE architecture (``AutoencoderKLFlux2()`` defaults); the Qwen3-4B text
encoder is only timed at the tiny shape (it is cached per instruction).

Run: ``python benchmarks/inference.py --shape tiny``;
``python benchmarks/inference.py --shape width --eval-batch 4 --repeats 2 --no-compile``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from _common import SHAPES, build_model, format_table, machine, median_seconds  # noqa: E402

from nowwam.modules.action_heads import FlowMatchingHead, RegressionHead  # noqa: E402
from nowwam.modules.policy import NowWAMActor  # noqa: E402

HEADS = {"regression (1 step)": RegressionHead(), "flow 4 steps": FlowMatchingHead(4), "flow 10 steps": FlowMatchingHead(10)}


def _inputs(model, shape, batch, device, dtype=torch.float32):
    bb = model.backbone
    h, w = shape.grid
    return (torch.randn(batch, bb.latent_channels, h, w, device=device, dtype=dtype),
            torch.randn(batch, shape.text_len, bb.text_dim, device=device, dtype=dtype),
            torch.ones(batch, shape.text_len, dtype=torch.bool, device=device),
            torch.randn(batch, bb.state_dim, device=device, dtype=dtype))


def _encoders(shape_name, device):
    from diffusers import AutoencoderKLFlux2

    from nowwam.modules.encoders.image import Flux2LatentEncoder
    from nowwam.modules.encoders.text import Qwen3TextEncoder

    if shape_name == "tiny":
        vae = Flux2LatentEncoder.tiny()
        text = Qwen3TextEncoder.tiny(max_length=SHAPES["tiny"].text_len)
    else:
        vae = Flux2LatentEncoder(AutoencoderKLFlux2().eval())  # the real architecture, random weights
        text = None
    return vae.to(device), text


def breakdown(model, shape, shape_name, batches, device, warmup, repeats, autocast):
    vae, text_encoder = _encoders(shape_name, device)
    rows = []
    h, w = shape.grid
    for batch in batches:
        latent, text, mask, state = _inputs(model, shape, batch, device)
        sigma = torch.zeros(batch, device=device)
        pixels = torch.rand(batch, 3, h * vae.downsample, w * vae.downsample, device=device) * 2 - 1
        like = torch.empty(batch, model.chunk_size, model.action_dim, device=device)
        with torch.no_grad(), autocast():
            ctx = model.backbone(latent, text, mask, sigma, state, compute_velocity=False)
            predict = model._predictor(ctx)
            if text_encoder is not None:
                words = [f"pick up the bowl number {i}" for i in range(batch)]

                def encode_text():
                    text_encoder.clear_cache()
                    return text_encoder.encode(words)

                t_text = median_seconds(encode_text, warmup=warmup, repeats=repeats, device=device)
            t_vae = median_seconds(lambda: vae.encode(pixels), warmup=warmup, repeats=repeats, device=device)
            t_backbone = median_seconds(lambda: model.backbone(latent, text, mask, sigma, state, compute_velocity=False),
                                        warmup=warmup, repeats=repeats, device=device)
            t_expert = median_seconds(lambda: model.head.sample(predict, like), warmup=warmup, repeats=repeats, device=device)
            t_chunk = median_seconds(lambda: model.act(latent, text, mask, state), warmup=warmup, repeats=repeats,
                                     device=device)
        text_ms = f"{t_text * 1e3:.2f}" if text_encoder is not None else "not measured (cached per instruction)"
        rows.append([batch, text_ms, round(t_vae * 1e3, 2), round(t_backbone * 1e3, 2), round(t_expert * 1e3, 2),
                     round(t_chunk * 1e3, 2), round((t_vae + t_chunk) * 1e3, 2)])
    return format_table(["batch", "text encode ms", "VAE encode ms", "backbone ms", "expert ms", "chunk (act) ms",
                         "VAE + chunk ms"], rows, "breakdown (per chunk; the text encode runs once per instruction)")


def kv_reuse(model, shape, batch, device, warmup, repeats, autocast):
    latent, text, mask, state = _inputs(model, shape, batch, device)
    sigma = torch.zeros(batch, device=device)
    like = torch.empty(batch, model.chunk_size, model.action_dim, device=device)
    rows, original = [], model.head
    try:
        for name, head in HEADS.items():
            model.head = head

            def recompute():
                def predict(actions, t):  # a fresh backbone pass for every expert step
                    ctx = model.backbone(latent, text, mask, sigma, state, compute_velocity=False)
                    return model._predictor(ctx)(actions, t)

                return head.sample(predict, like)

            with torch.no_grad(), autocast():
                reuse = median_seconds(lambda: model.act(latent, text, mask, state), warmup=warmup, repeats=repeats,
                                       device=device)
                again = median_seconds(recompute, warmup=warmup, repeats=repeats, device=device)
            rows.append([name, round(reuse * 1e3, 2), round(again * 1e3, 2), f"{again / reuse:.2f}x"])
    finally:
        model.head = original
    return format_table(["head", "K/V reuse ms", "backbone per step ms", "speed-up"], rows,
                        f"K/V reuse vs recomputing the backbone at every expert step (batch {batch})")


def eager_vs_compiled(model, shape, batch, device, warmup, repeats, bf16, compile):
    from tensordict import TensorDict

    latent, text, mask, state = _inputs(model, shape, batch, device)
    td = TensorDict({"observation": {"latent": latent, "text_embeds": text, "text_mask": mask, "state": state}},
                    [batch], device=device)
    settings = [("eager", False, False)]
    if compile:
        settings.append(("torch.compile (fullgraph)", True, False))
    if bf16:
        settings.append(("eager bf16 autocast", False, True))
        if compile:
            settings.append(("torch.compile bf16 autocast", True, True))
    rows, base = [], None
    for name, compiled, half in settings:
        actor = NowWAMActor(model)
        if compiled:
            torch._dynamo.reset()
            actor.compile(fullgraph=True)
        autocast = torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=half)

        def call():
            with autocast:
                return actor(td.clone(False))

        seconds = median_seconds(call, warmup=max(warmup, 2 if compiled else 1), repeats=repeats, device=device)
        base = base or seconds
        rows.append([name, round(seconds * 1e3, 2), f"{base / seconds:.2f}x"])
    return format_table(["actor", "ms / chunk", "speed-up vs eager"], rows,
                        f"eager vs compiled NowWAMActor (batch {batch}, head {type(model.head).__name__})")


def run(shape_name="tiny", *, eval_batch=8, warmup=1, repeats=5, device="cpu", compile=True, bf16=False,
        tables=("breakdown", "kv", "compile")) -> str:
    shape = SHAPES[shape_name]
    torch.manual_seed(0)
    model = build_model(shape, device=device).eval()
    autocast = lambda: torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16)  # noqa: E731
    out = [f"inference: shape={shape.name} (blocks {shape.double}+{shape.single}, width {shape.width}, text "
           f"{shape.text_len}x{shape.text_dim}, {shape.visual_tokens} visual tokens, expert {shape.expert_width}); "
           f"{'bf16 autocast' if bf16 else 'fp32'} for tables 1-2; median of {repeats} after warm-up, "
           f"{_common.CLOCK} clock\n"
           f"machine: {machine(device)}"]
    if "breakdown" in tables:
        out.append(breakdown(model, shape, shape_name, sorted({1, eval_batch}), device, warmup, repeats, autocast))
    if "kv" in tables:
        out.append(kv_reuse(model, shape, 1, device, warmup, repeats, autocast))
    if "compile" in tables:
        out.append(eager_vs_compiled(model, shape, 1, device, warmup, repeats, bf16, compile))
    return "\n\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shape", choices=sorted(SHAPES), default="tiny")
    p.add_argument("--eval-batch", type=int, default=8)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast rows (meant for a GPU)")
    p.add_argument("--tables", nargs="+", choices=["breakdown", "kv", "compile"], default=["breakdown", "kv", "compile"])
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                   help="cpu: process CPU time, steadier on a shared CPU machine (meaningless on a GPU)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    _common.CLOCK = args.clock
    print(run(args.shape, eval_batch=args.eval_batch, warmup=args.warmup, repeats=args.repeats, device=args.device,
              compile=not args.no_compile, bf16=args.bf16, tables=args.tables))


if __name__ == "__main__":
    main()
