"""Training-step cost of NowWAM (one visual stream) vs a future-target stream.

The paper reports 392 vs 784 visual tokens and 1.63 s vs 2.85 s per step on
2xH200 with FLUX.2-klein-4B. This script measures the same comparison side by
side, in one process, for a FLUX.2-shaped backbone of configurable size
(CPU-sized by default), and prints a table of step time, peak memory (CUDA)
and the ratio.

Run: ``python benchmarks/bench_visual_targets.py [--width 256 --blocks 2 2 --steps 5]``
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from nowwam.modules import Flux2Backbone, NowWAM
from nowwam.objectives import NowWAMLoss


def batch(model: NowWAM, b: int, h: int, w: int, text_len: int, device) -> TensorDict:
    bb = model.backbone
    return TensorDict(
        {
            "observation": {
                "latent": torch.randn(b, bb.latent_channels, h, w),
                "state": torch.randn(b, bb.state_dim),
                "text_embeds": torch.randn(b, text_len, bb.text_dim),
                "text_mask": torch.ones(b, text_len, dtype=torch.bool),
            },
            "visual_target": {"latent": torch.randn(b, bb.latent_channels, h, w)},
            "vla_action": {"chunk": torch.randn(b, model.chunk_size, model.action_dim)},
        },
        [b],
        device=device,
    )


def time_variant(model: NowWAM, data: TensorDict, steps: int, **loss_kwargs) -> tuple[float, float | None]:
    loss = NowWAMLoss(model, **loss_kwargs)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5)
    cuda = data.device.type == "cuda"

    def step():
        out = loss(data)
        opt.zero_grad(set_to_none=True)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()

    step()  # warm-up
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if cuda:
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / steps
    return dt, (torch.cuda.max_memory_allocated() / 2**30 if cuda else None)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--head-dim", type=int, default=32)
    p.add_argument("--blocks", type=int, nargs=2, default=(2, 2), metavar=("DOUBLE", "SINGLE"))
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--grid", type=int, nargs=2, default=(14, 28), help="latent token grid (paper: 14 x 28 = 392)")
    p.add_argument("--text-len", type=int, default=128)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    torch.manual_seed(0)
    dim = args.heads * args.head_dim
    backbone = Flux2Backbone.tiny(
        num_layers=args.blocks[0], num_single_layers=args.blocks[1], num_attention_heads=args.heads,
        attention_head_dim=args.head_dim, joint_attention_dim=dim, axes_dims_rope=(args.head_dim // 4,) * 4,
        timestep_guidance_channels=64,
    )
    model = NowWAM(backbone, expert_width=dim).to(args.device)
    data = batch(model, args.batch, *args.grid, args.text_len, args.device)
    n = args.grid[0] * args.grid[1]
    rows = [
        ("NowWAM (current target)", n, *time_variant(model, data, args.steps)),
        ("future target (ImageWAM-style)", 2 * n, *time_variant(model, data, args.steps, visual_target="future",
                                                                 target_offset=16)),
    ]
    print(f"device={args.device} width={dim} blocks={tuple(args.blocks)} batch={args.batch} text={args.text_len}")
    print(f"{'variant':34s} {'visual tokens':>13s} {'s/step':>9s} {'peak GiB':>9s} {'vs NowWAM':>9s}")
    base = rows[0][2]
    for name, tokens, dt, mem in rows:
        mem_s = f"{mem:9.2f}" if mem is not None else f"{'n/a':>9s}"
        print(f"{name:34s} {tokens:13d} {dt:9.3f} {mem_s} {dt / base:8.2f}x")


if __name__ == "__main__":
    main()
