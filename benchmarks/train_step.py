"""Training-step cost of NowWAM against the future-target and the other ablation variants.

The paper's efficiency table (2 x H200, batch 64, pruned FLUX.2-klein-4B,
cached text / VAE features): NowWAM 392 visual tokens, 1.63 s/step, 74.3 GiB;
the future-target baseline 784 tokens, 2.85 s/step, 78.9 GiB (1.75x the
time). This script times one optimiser step (loss forward, backward,
optimiser) of every variant side by side in one process on the same model and
batch, and prints step time, peak memory (CUDA max allocated on a GPU, RSS
growth on a CPU) and both ratios against NowWAM. Folds in the former
``bench_visual_targets.py``.

Shapes (``--shape``): ``tiny`` (the tests' model), ``width`` (the real
per-block width 24 x 128 = 3072, text dim 7680, 128 text + 392 visual tokens,
with 1 + 1 blocks so it fits a CPU; ``--blocks`` changes that) and
``klein4b`` (5 + 10 blocks, GPU only).

Run: ``python benchmarks/train_step.py --shape tiny``;
``python benchmarks/train_step.py --shape width --batch 1 --variants nowwam future --optimizer sgd``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    SHAPES, PeakMemory, build_model, format_table, machine, median_times, saved_activation_bytes,
)

from nowwam.modules import NowWAM  # noqa: E402
from nowwam.objectives import NowWAMLoss  # noqa: E402

#: loss options of each variant and its number of visual streams
VARIANTS: dict[str, tuple[dict, int]] = {
    "nowwam": ({}, 1),
    "future": ({"visual_target": "future", "target_offset": 16}, 2),
    "past": ({"visual_target": "past", "target_offset": 16}, 2),
    "separate_current": ({"visual_target": "separate_current"}, 2),
    "uniform_sigma": ({"sigma_sampling": "uniform"}, 1),
    "clean_only": ({"sigma_sampling": "clean"}, 1),
    "no_visual_loss": ({"visual_loss": False}, 1),
}


def make_batch(model: NowWAM, batch: int, grid: tuple[int, int], text_len: int, device) -> TensorDict:
    """A random training batch with cached text features and latents (as the authors train)."""
    bb = model.backbone
    h, w = grid
    return TensorDict(
        {
            "observation": {
                "latent": torch.randn(batch, bb.latent_channels, h, w),
                "state": torch.randn(batch, bb.state_dim),
                "text_embeds": torch.randn(batch, text_len, bb.text_dim),
                "text_mask": torch.ones(batch, text_len, dtype=torch.bool),
            },
            "visual_target": {"latent": torch.randn(batch, bb.latent_channels, h, w)},
            "vla_action": {"chunk": torch.rand(batch, model.chunk_size, model.action_dim) * 2 - 1},
            "action_is_pad": torch.zeros(batch, model.chunk_size, dtype=torch.bool),
        },
        [batch],
        device=device,
    )


def make_optimizer(name: str, model: torch.nn.Module):
    if name == "adamw":
        return torch.optim.AdamW(model.parameters(), lr=1e-5)
    if name == "sgd":
        return torch.optim.SGD(model.parameters(), lr=1e-5)
    if name == "none":
        return None
    raise ValueError(f"unknown optimizer {name!r}; use adamw, sgd or none")


def run(shape_name: str = "tiny", *, batch: int = 2, variants=None, blocks=None, optimizer: str = "adamw",
        warmup: int = 1, repeats: int = 3, device: str = "cpu", bf16: bool = False, compile: bool = False,
        rows_out: list | None = None) -> str:
    """Time every variant; returns the table (and appends its rows to ``rows_out``)."""
    shape = SHAPES[shape_name]
    if blocks is not None:
        shape = shape.with_blocks(*blocks)
    variants = list(variants or VARIANTS)
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise ValueError(f"unknown variants {unknown}; known: {sorted(VARIANTS)}")
    torch.manual_seed(0)
    model = build_model(shape, device=device)
    data = make_batch(model, batch, shape.grid, shape.text_len, device)
    params = sum(p.numel() for p in model.parameters())
    rows, base = [], None
    for name in variants:
        options, streams = VARIANTS[name]
        loss = NowWAMLoss(model, **options)
        opt = make_optimizer(optimizer, model)
        forward = torch.compile(loss, fullgraph=True) if compile else loss

        def step():
            with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
                out = forward(data)
                total = sum(v for k, v in out.items() if k.startswith("loss_"))
            total.backward()
            if opt is not None:
                opt.step()
            model.zero_grad(set_to_none=True)

        def loss_only():
            with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
                out = loss(data)
                return sum(v for k, v in out.items() if k.startswith("loss_"))

        saved = saved_activation_bytes(loss_only, model.parameters())
        step()  # first step outside the memory window: optimiser state, compilation
        with PeakMemory(device) as mem:
            seconds, cpu = median_times(step, warmup=max(warmup - 1, 0), repeats=repeats, device=device)
        base = base or (seconds, mem.peak_bytes, saved, cpu)
        rows.append([name, streams * shape.visual_tokens, round(seconds, 4), f"{seconds / base[0]:.2f}x",
                     round(cpu, 4), f"{cpu / base[3]:.2f}x", round(saved / 2**20, 1),
                     f"{saved / max(base[2], 1):.2f}x", round(mem.peak_bytes / 2**20, 1)])
        del opt, loss, forward
    title = (f"train_step: shape={shape.name} (blocks {shape.double}+{shape.single}, width {shape.width}, text "
             f"{shape.text_len}x{shape.text_dim}, expert {shape.expert_width}, {params / 1e6:.1f} M params), batch={batch}, "
             f"optimizer={optimizer}, {'bf16 autocast' if bf16 else 'fp32'}{', compiled' if compile else ''}; "
             f"median of {repeats} after warm-up; peak: {PeakMemory(device).kind}\nmachine: {machine(device)}")
    if rows_out is not None:
        rows_out.extend(rows)
    return format_table(["variant", "visual tokens", "s/step (wall)", "wall vs NowWAM", "CPU s/step", "CPU vs NowWAM",
                         "saved activations MiB", "activations vs NowWAM", "peak MiB"], rows, title)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shape", choices=sorted(SHAPES), default="tiny")
    p.add_argument("--blocks", type=int, nargs=2, metavar=("DOUBLE", "SINGLE"), help="override the shape's blocks")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--variants", nargs="+", choices=sorted(VARIANTS))
    p.add_argument("--optimizer", choices=["adamw", "sgd", "none"], default="adamw")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (the authors' GPU setting)")
    p.add_argument("--compile", action="store_true", help="torch.compile(loss, fullgraph=True)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    if args.shape == "klein4b" and torch.device(args.device).type != "cuda":
        p.error("--shape klein4b (5 + 10 blocks at width 3072) needs a GPU; use --shape width on a CPU")
    print(run(args.shape, batch=args.batch, variants=args.variants, blocks=args.blocks, optimizer=args.optimizer,
              warmup=args.warmup, repeats=args.repeats, device=args.device, bf16=args.bf16, compile=args.compile))


if __name__ == "__main__":
    main()
