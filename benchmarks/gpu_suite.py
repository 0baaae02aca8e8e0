"""The GPU rows in one prepared run (at most ~5 minutes on one GPU); writes its tables to a file.

At the authors' pruned FLUX.2-klein-4B shape (5 double + 10 single blocks,
24 x 128, text 128 x 7680, 392 visual tokens, expert 1024) with random
weights, under bf16 autocast over fp32 weights (the authors' setting):

1. training step, NowWAM vs the future-target variant, at batch 8 and 16:
   step time, CUDA peak memory and their ratios (AdamW); a batch that does not
   fit is reported as ``OOM``, not hidden;
2. the floor: FLOPs of one NowWAM training step (counted by
   :class:`torch.utils.flop_counter.FlopCounterMode`) over the device's
   measured matmul rate, against the measured step time;
3. action-chunk latency at batch 1: eager and ``torch.compile`` (fp32 and bf16);
4. the actor's inference precisions (:data:`nowwam.modules.precision.PRECISIONS`:
   fp32, bf16 weights and inputs, bf16 weights with an fp32 residual stream and
   softmax -- the authors' scored path): latency, CUDA peak memory and the
   chunk's largest deviation from the fp32 chunk (same weights, same noise).

On a CPU it runs the same code at the tiny shape, so CI smoke-tests it
(``--shape tiny``, the default without a GPU).

Run: ``python benchmarks/gpu_suite.py --out gpu_suite.md`` (GPU);
``python benchmarks/gpu_suite.py --shape tiny --out /tmp/gpu_suite_cpu.md`` (CPU smoke).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inference  # noqa: E402
import train_step  # noqa: E402
from _common import SHAPES, build_model, format_table, machine, median_seconds  # noqa: E402

from nowwam.modules.policy import NowWAMActor  # noqa: E402
from nowwam.modules.precision import PRECISIONS  # noqa: E402
from nowwam.objectives import NowWAMLoss  # noqa: E402


def matmul_rate(device, dtype, n: int) -> float:
    """Measured FLOP/s of an ``n x n`` matmul on ``device``."""
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    seconds = median_seconds(lambda: a @ b, warmup=2, repeats=5, device=device)
    return 2 * n**3 / seconds


def floor_table(shape_name, batch, device, bf16, measured_step_s) -> str:
    from torch.utils.flop_counter import FlopCounterMode

    shape = SHAPES[shape_name]
    torch.manual_seed(0)
    model = build_model(shape, device=device)
    data = train_step.make_batch(model, batch, shape.grid, shape.text_len, device)
    loss = NowWAMLoss(model)
    counter = FlopCounterMode(display=False)
    with counter, torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
        out = loss(data)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    flops = counter.get_total_flops()
    dtype = torch.bfloat16 if bf16 else torch.float32
    rate = matmul_rate(device, dtype, 8192 if torch.device(device).type == "cuda" else 512)
    floor = flops / rate
    # significant digits, not decimals: the tiny CPU shape's floor is far below 1e-4 s
    rows = [[batch, f"{flops / 1e12:.3g}", f"{rate / 1e12:.3g}", f"{floor:.3g}",
             "n/a" if measured_step_s is None else f"{measured_step_s:.3g}",
             "n/a" if measured_step_s is None else f"{measured_step_s / floor:.2f}x"]]
    del model, loss, data
    return format_table(["batch", "TFLOP / step (fwd+bwd)", f"measured {dtype} matmul TFLOP/s", "floor s/step",
                         "measured s/step", "measured / floor"], rows,
                        "floor: FLOPs of one NowWAM training step over the measured matmul rate (optimiser excluded)")


def precision_table(shape_name: str, device: str, warmup: int = 1, repeats: int = 3) -> str:
    """One row per inference precision of :class:`NowWAMActor` at batch 1 (weights rebuilt per row)."""
    from tensordict import TensorDict

    shape, cuda = SHAPES[shape_name], torch.device(device).type == "cuda"
    rows, ref, base = [], None, None
    for precision in PRECISIONS:
        torch.manual_seed(0)  # the same random weights in every row
        model = build_model(shape, device=device).eval()
        latent, text, mask, state = inference._inputs(model, shape, 1, device)
        td = TensorDict({"observation": {"latent": latent, "text_embeds": text, "text_mask": mask, "state": state}},
                        [1], device=device)
        actor = NowWAMActor(model, precision=precision)
        generator = lambda: torch.Generator(device=device).manual_seed(0)  # noqa: E731

        def call():
            actor.generator = generator()  # the same noise in every call and row
            return actor(td.clone(False))["vla_action", "chunk"]

        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        seconds = median_seconds(call, warmup=warmup, repeats=repeats, device=device)
        peak = f"{torch.cuda.max_memory_allocated() / 2**30:.2f}" if cuda else "n/a"
        chunk = call().float()
        ref = chunk if ref is None else ref
        base = base or seconds
        deviation = ((chunk - ref).abs().max() / ref.abs().max().clamp_min(1e-12)).item()
        rows.append([precision, round(seconds * 1e3, 2), f"{base / seconds:.2f}x", peak, f"{deviation:.2e}"])
        del model, actor
    return format_table(["precision", "ms / chunk", "speed-up vs fp32", "CUDA peak GiB", "max |chunk - fp32| / max |fp32|"],
                        rows, "NowWAMActor inference precision (batch 1, eager)")


def run(shape_name: str, device: str, batches=(8, 16), repeats: int = 3, compile: bool = True) -> str:
    bf16 = torch.device(device).type == "cuda"
    start = time.perf_counter()
    out = [f"# gpu_suite: shape={shape_name}, device={device}\n\nmachine: {machine(device)}"]
    measured = {}
    for batch in batches:
        try:
            rows: list = []
            out.append(train_step.run(shape_name, batch=batch, variants=["nowwam", "future"], optimizer="adamw",
                                      warmup=1, repeats=repeats, device=device, bf16=bf16, rows_out=rows))
            measured[batch] = float(rows[0][2])  # the NowWAM row's wall s/step
        except torch.cuda.OutOfMemoryError as err:
            out.append(f"train_step batch {batch}: OOM ({str(err).splitlines()[0]})")
        if torch.device(device).type == "cuda":
            torch.cuda.empty_cache()
    first = batches[0]
    out.append(floor_table(shape_name, first, device, bf16, measured.get(first)))
    if torch.device(device).type == "cuda":
        torch.cuda.empty_cache()
    model = build_model(SHAPES[shape_name], device=device).eval()
    out.append(inference.eager_vs_compiled(model, SHAPES[shape_name], 1, device, warmup=2, repeats=repeats * 3,
                                           bf16=True, compile=compile))
    del model
    out.append(precision_table(shape_name, device, warmup=2, repeats=repeats * 3))
    out.append(f"total wall time of the suite: {time.perf_counter() - start:.0f} s")
    return "\n\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    has_gpu = torch.cuda.is_available()
    p.add_argument("--shape", choices=sorted(SHAPES), default="klein4b" if has_gpu else "tiny")
    p.add_argument("--device", default="cuda" if has_gpu else "cpu")
    p.add_argument("--batches", type=int, nargs="+", default=[8, 16])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--out", default="gpu_suite.md", help="file the tables are written to")
    args = p.parse_args(argv)
    if args.shape == "klein4b" and torch.device(args.device).type != "cuda":
        p.error("--shape klein4b needs a GPU; on a CPU use --shape tiny (the smoke run)")
    text = run(args.shape, args.device, tuple(args.batches), args.repeats, compile=not args.no_compile)
    Path(args.out).write_text(text + "\n")
    print(text)
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
