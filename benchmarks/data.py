"""Replay-buffer sampling against the training step, and the one-off cost of building caches.

The loader must never be the bottleneck: for each shape the table gives the
samples/s of the training replay buffer (memory-mapped storage, the
project's :class:`~nowwam.training.sampler.EpochShuffleSampler`, text
features gathered per task by :class:`~nowwam.data.cache.GatherFromTable`),
the samples/s the training step consumes, and their ratio (headroom > 1:
the loader keeps up).

* ``tutorial``: two 64 px cameras side by side -> latent ``[128, 4, 8]``,
  32 text tokens x 48, batch 16; its training step (the tutorial's tiny
  model) is timed here, in the same process.
* ``authors``: 224 x 448 -> latent ``[128, 14, 28]``, 128 text tokens x 7680,
  batch 64; the training step consumes 64 samples per 1.63 s (the paper's
  2 x H200 figure; not measured here).

The cache table times :func:`~nowwam.data.cache.build_cache` with the tiny VAE
(tutorial) and the VAE encode of the real FLUX.2 VAE architecture with random
weights at 224 x 448 (authors), per 1,000 frames.

Run: ``python benchmarks/data.py --frames 512 --repeats 5``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHAPES, build_model, format_table, machine, median_times  # noqa: E402

PAPER_STEP_S, PAPER_BATCH = 1.63, 64

LAYOUTS = {
    "tutorial": dict(latent=(128, 4, 8), text=(32, 48), batch=16, tasks=10),
    "authors": dict(latent=(128, 14, 28), text=(128, 7680), batch=64, tasks=40),
}


def make_buffer(layout: dict, frames: int, folder: str):
    from torchrl.data import LazyMemmapStorage, ReplayBuffer

    from nowwam.data.cache import GatherFromTable
    from nowwam.training.sampler import EpochShuffleSampler

    data = TensorDict({
        "observation": {"latent": torch.randn(frames, *layout["latent"]), "state": torch.randn(frames, 8)},
        "vla_action": {"chunk": torch.randn(frames, 16, 7)},
        "action_is_pad": torch.zeros(frames, 16, dtype=torch.bool),
        "task_index": torch.randint(layout["tasks"], (frames,)),
    }, [frames])
    table = TensorDict({("observation", "text_embeds"): torch.randn(layout["tasks"], *layout["text"]),
                        ("observation", "text_mask"): torch.ones(layout["tasks"], layout["text"][0], dtype=torch.bool)},
                       [layout["tasks"]])
    buffer = ReplayBuffer(storage=LazyMemmapStorage(frames, scratch_dir=folder), sampler=EpochShuffleSampler(seed=0),
                          batch_size=layout["batch"], transform=GatherFromTable(table))
    buffer.extend(data)
    return buffer


def _tutorial_step(batch: int, repeats: int) -> tuple[float, float]:
    import train_step  # the sibling benchmark (benchmarks/ is on sys.path)

    from nowwam.objectives import NowWAMLoss

    shape = SHAPES["tiny"]
    shape = type(shape)("tutorial", 2, 2, 4, 16, 48, 32, (4, 8), 2.0, 32, 32)
    torch.manual_seed(0)
    model = build_model(shape)
    data = train_step.make_batch(model, batch, shape.grid, shape.text_len, "cpu")
    loss, opt = NowWAMLoss(model), torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        out = loss(data)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return median_times(step, warmup=1, repeats=repeats)


def loader_table(frames: int, repeats: int) -> str:
    rows = []
    with tempfile.TemporaryDirectory(prefix="nowwam_bench_data_") as folder:
        for name, layout in LAYOUTS.items():
            buffer = make_buffer(layout, frames, f"{folder}/{name}")
            wall, cpu = median_times(buffer.sample, warmup=1, repeats=repeats)
            batch = layout["batch"]
            if name == "tutorial":
                step_wall, step_cpu = _tutorial_step(batch, repeats)
                need, source = batch / step_cpu, "measured here (CPU time)"
            else:
                need, source = PAPER_BATCH / PAPER_STEP_S, "paper: 64 per 1.63 s on 2 x H200"
            rows.append([name, f"{layout['latent']}", f"{layout['text']}", batch, round(batch / wall, 1),
                         round(batch / cpu, 1), round(need, 1), source, f"{batch / cpu / need:.1f}x"])
            del buffer
    return format_table(["shape", "latent", "text", "batch", "samples/s (wall)", "samples/s (CPU)",
                         "training consumes samples/s", "training step from", "headroom (CPU)"], rows,
                        f"replay buffer vs training step ({frames} memory-mapped frames, median of {repeats} batches)")


def cache_table(items: int, repeats: int, real_vae: bool = True) -> str:
    from diffusers import AutoencoderKLFlux2

    from nowwam.data.cache import build_cache
    from nowwam.modules.encoders.image import Flux2LatentEncoder

    rows = []
    tiny = Flux2LatentEncoder.tiny()
    pixels = torch.rand(items, 3, 64, 128) * 2 - 1
    with tempfile.TemporaryDirectory(prefix="nowwam_bench_cache_") as folder:
        start, start_cpu = time.perf_counter(), time.process_time()
        build_cache(folder, pixels, tiny.encode, cache_id="tiny-vae", dataset_fingerprint="bench", resolution=(64, 128),
                    batch_size=32, progress=False)
        wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    rows.append(["tutorial: tiny VAE, 64 x 128, build_cache", items, round(wall / items * 1e3, 2),
                 round(cpu / items * 1e3, 2), round(cpu / items * 1000, 1)])
    if not real_vae:
        return format_table(["cache", "frames timed", "wall ms/frame", "CPU ms/frame", "CPU s per 1,000 frames"], rows,
                            "one-off cache build cost (tiny VAE only)")
    real = Flux2LatentEncoder(AutoencoderKLFlux2().eval())
    batch = torch.rand(2, 3, 224, 448) * 2 - 1
    with torch.no_grad():
        wall, cpu = median_times(lambda: real.encode(batch), warmup=1, repeats=repeats)
    rows.append(["authors: FLUX.2 VAE architecture (random), 224 x 448, encode", 2, round(wall / 2 * 1e3, 1),
                 round(cpu / 2 * 1e3, 1), round(cpu / 2 * 1000, 1)])
    return format_table(["cache", "frames timed", "wall ms/frame", "CPU ms/frame", "CPU s per 1,000 frames"], rows,
                        "one-off cache build cost (text features: one encode per distinct instruction)")


def run(frames: int = 512, repeats: int = 5, cache_items: int = 64, real_vae: bool = True) -> str:
    return "\n\n".join([f"data benchmark; machine: {machine()}", loader_table(frames, repeats),
                        cache_table(cache_items, max(1, repeats // 2), real_vae)])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=512, help="frames in each benchmark replay buffer")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cache-items", type=int, default=64)
    p.add_argument("--no-real-vae", action="store_true", help="skip the (slow on a CPU) real-architecture VAE row")
    args = p.parse_args(argv)
    print(run(args.frames, args.repeats, args.cache_items, real_vae=not args.no_real_vae))


if __name__ == "__main__":
    main()
