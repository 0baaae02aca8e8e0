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

The frames table sizes the camera storage (issue 23) on a generated LeRobot
v2.1 dataset of mp4 files (two cameras, smooth moving content with sensor
noise; H.264 as LeRobot writes it with ``g=2``, and AV1 when PyAV encodes it):
bytes on disk per frame and samples/s at batch 64 for (a) the memmap
conversion at the source size, (b) the memmap conversion resized to 224,
(c) decode-on-read (:mod:`nowwam.data.decode_on_read`) with 1 and 2
DataLoader workers (8 projected linearly from 2: one core per worker), plus
the conversion's frames/s, and projects the authors' four-suite set.

Run: ``python benchmarks/data.py --frames 512 --repeats 5`` (add
``--frames-table`` for the camera-storage table; ``--only-frames`` skips the
other two).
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


#: the authors' four LIBERO suites: ~300 k frames, two 512 x 512 cameras
AUTHORS_FRAMES, AUTHORS_SIDE, AUTHORS_STORED = 300_000, 512, 256


def _camera_frames(length: int, side: int, seed: int):
    """Smooth gradients, two moving squares and +-4 sensor noise: compresses like a tabletop camera, not like noise."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    base = torch.stack([xx * 200 // side + 20, yy * 180 // side + 30, (xx + yy) * 90 // side + 60], -1).float()
    out = base.unsqueeze(0).repeat(length, 1, 1, 1)
    q = side // 6
    for t in range(length):
        for k, colour in enumerate(([220.0, 40, 40], [40, 200, 60])):
            o = int((t * (3 + k) + seed * 7 + k * side // 3) % (side - q))
            out[t, o:o + q, (o * (k + 1)) % (side - q):(o * (k + 1)) % (side - q) + q] = torch.tensor(colour)
    out += torch.randint(-4, 5, out.shape, generator=g).float()
    return out.clamp(0, 255).to(torch.uint8)


def _write_video_dataset(root: Path, episodes: int, length: int, side: int, codec: str) -> float:
    from nowwam.data import LeRobotWriter

    start = time.perf_counter()
    with LeRobotWriter(root, fps=10, camera_features=["observation.images.image", "observation.images.wrist_image"],
                       video=True, video_codec=codec) as w:
        for e in range(episodes):
            g = torch.Generator().manual_seed(e)
            w.add_episode({"observation.images.image": _camera_frames(length, side, e),
                           "observation.images.wrist_image": _camera_frames(length, side, 1000 + e).flip(1).contiguous(),
                           "observation.state": torch.randn(length, 8, generator=g),
                           "action": torch.randn(length, 7, generator=g).clamp(-1, 1)}, task=f"task {e % 10}")
    return time.perf_counter() - start


def _folder_bytes(path: Path, pattern: str = "*") -> int:
    return sum(f.stat().st_blocks * 512 for f in path.rglob(pattern) if f.is_file())


def _rate_rb(ds, batch: int, batches: int) -> float:
    rb = ds.replay_buffer(batch, attach_instruction=False)
    rb.sample()
    start = time.perf_counter()
    for _ in range(batches):
        rb.sample()
    return batch * batches / (time.perf_counter() - start)


def _rate_loader(rows, batch: int, batches: int, workers: int) -> float:
    # uniform with replacement, as the memmap replay buffer samples: as many batches as asked, whatever the size
    sampler = torch.utils.data.RandomSampler(rows, replacement=True, num_samples=batch * (batches + 1),
                                             generator=torch.Generator().manual_seed(0))
    loader = torch.utils.data.DataLoader(rows, batch_size=batch, sampler=sampler, num_workers=workers,
                                         collate_fn=torch.stack)
    it = iter(loader)
    next(it)  # workers started, files opened
    start = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            next(it)
            n += 1
        except StopIteration:
            break
    rate = batch * n / (time.perf_counter() - start)
    del it, loader
    return rate


def frames_table(episodes: int = 100, length: int = 30, sides=(256, 512), codecs=("libx264", "libsvtav1"),
                 workers=(1, 2), batch: int = 64, batches: int = 4, resized: int = 224) -> str:
    """Camera storage: bytes per frame and samples/s of memmap (source / resized) and decode-on-read."""
    from nowwam.data import load_lerobot
    from nowwam.data.decode_on_read import load_lerobot_decode_on_read

    rows, measured = [], {}
    frames = episodes * length
    with tempfile.TemporaryDirectory(prefix="nowwam_bench_frames_") as folder:
        for codec in codecs:
            for side in sides:
                src = Path(folder) / f"{codec}_{side}"
                gen_s = _write_video_dataset(src, episodes, length, side, codec)
                mp4 = _folder_bytes(src) / frames
                t0 = time.perf_counter()
                mm = load_lerobot(src, Path(folder) / f"mm_{codec}_{side}", gripper=None, progress=False)
                conv_src = frames / (time.perf_counter() - t0)
                t0 = time.perf_counter()
                rs = load_lerobot(src, Path(folder) / f"rs_{codec}_{side}", gripper=None, image_size=resized, progress=False)
                conv_rs = frames / (time.perf_counter() - t0)
                dor = load_lerobot_decode_on_read(src, Path(folder) / f"dor_{codec}_{side}", gripper=None, progress=False)
                dor_bytes = mp4 + _folder_bytes(dor.dataset.path / "frames") / frames
                b = min(batch, frames)
                r_mm, r_rs = _rate_rb(mm, b, batches), _rate_rb(rs, b, batches)
                r_dor = {w: _rate_loader(dor, b, batches, w) for w in workers}
                label = f"{codec} {side}px"
                rows.append([label, "(a) memmap, source size", round(_folder_bytes(mm.path / "frames") / frames / 1024, 1),
                             round(r_mm, 1), round(conv_src, 1), ""])
                rows.append([label, f"(b) memmap, resized to {resized}", round(_folder_bytes(rs.path / "frames") / frames / 1024, 1),
                             round(r_rs, 1), round(conv_rs, 1), ""])
                for w, r in r_dor.items():
                    rows.append([label, f"(c) decode-on-read, {w} worker{'s' if w > 1 else ''}", round(dor_bytes / 1024, 1),
                                 round(r, 1), "", ""])
                top = max(r_dor)
                projected = r_dor[top] * 8 / top if top > 0 else r_dor[top]
                rows.append([label, "(c) decode-on-read, 8 workers (projected)", round(dor_bytes / 1024, 1),
                             round(projected, 1), "", f"generated in {gen_s:.0f} s"])
                measured[(codec, side)] = dict(mp4=mp4, dor=projected, conv_rs=conv_rs, conv_src=conv_src,
                                               one=r_dor[min(r_dor)])
                del mm, rs, dor
    table = format_table(["dataset", "storage", "KiB on disk per frame", f"samples/s (batch {batch})",
                          "conversion frames/s", "note"], rows,
                         f"camera storage ({episodes} episodes x {length} frames, two cameras, {batches} batches timed)")
    return table + "\n\n" + _projection(measured, resized)


def _projection(measured: dict, resized: int) -> str:
    need = PAPER_BATCH / PAPER_STEP_S
    cam = 2 * 3  # two cameras, 3 channels
    rows = []
    for (codec, side), m in sorted(measured.items()):
        if side != AUTHORS_SIDE:
            continue
        gib = 1 << 30
        rows.append([f"(a) memmap at {AUTHORS_SIDE}", round(AUTHORS_FRAMES * cam * AUTHORS_SIDE ** 2 / gib, 1),
                     round(AUTHORS_FRAMES / m["conv_src"] / 3600, 2), "memmap reads: yes", codec])
        for stored in (AUTHORS_STORED, resized):
            rows.append([f"(b) memmap resized to {stored}", round(AUTHORS_FRAMES * cam * stored ** 2 / gib, 1),
                         round(AUTHORS_FRAMES / m["conv_rs"] / 3600, 2), "memmap reads: yes", codec])
        ok = "yes" if m["dor"] >= need else "no"
        rows.append(["(c) decode-on-read", round(AUTHORS_FRAMES * m["mp4"] / gib, 1), 0.0,
                     f"{m['dor']:.0f} samples/s (8 workers) vs {need:.1f} needed: {ok}", codec])
    return format_table(["authors' four suites (300 k frames, 2 x 512 x 512)", "GiB on disk", "conversion h (one core)",
                         f"keeps up with 64 per {PAPER_STEP_S} s (2 x H200, paper; no GPU here)", "codec measured"], rows,
                        "projection")


def run(frames: int = 512, repeats: int = 5, cache_items: int = 64, real_vae: bool = True,
        frames_kw: dict | None = None, only_frames: bool = False) -> str:
    parts = [f"data benchmark; machine: {machine()}"]
    if not only_frames:
        parts += [loader_table(frames, repeats), cache_table(cache_items, max(1, repeats // 2), real_vae)]
    if frames_kw is not None:
        parts.append(frames_table(**frames_kw))
    return "\n\n".join(parts)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=512, help="frames in each benchmark replay buffer")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cache-items", type=int, default=64)
    p.add_argument("--no-real-vae", action="store_true", help="skip the (slow on a CPU) real-architecture VAE row")
    p.add_argument("--frames-table", action="store_true", help="add the camera-storage table (generates mp4 datasets)")
    p.add_argument("--only-frames", action="store_true", help="only the camera-storage table")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--length", type=int, default=30, help="frames per episode")
    p.add_argument("--sides", type=int, nargs="+", default=[256, 512])
    p.add_argument("--codecs", nargs="+", default=["libx264", "libsvtav1"])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--batches", type=int, default=4)
    args = p.parse_args(argv)
    frames_kw = None
    if args.frames_table or args.only_frames:
        frames_kw = dict(episodes=args.episodes, length=args.length, sides=tuple(args.sides), codecs=tuple(args.codecs),
                         workers=tuple(args.workers), batches=args.batches)
    print(run(args.frames, args.repeats, args.cache_items, real_vae=not args.no_real_vae, frames_kw=frames_kw,
              only_frames=args.only_frames))


if __name__ == "__main__":
    main()
