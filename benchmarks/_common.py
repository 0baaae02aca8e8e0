"""Shared helpers of the benchmark scripts: model shapes, timing, peak memory, tables.

Every benchmark measures its variants side by side in one process, reports
the median over ``repeats`` calls after ``warmup`` calls, and prints a plain
text table (also returned, so ``gpu_suite.py`` can write it to a file).
"""
from __future__ import annotations

import os
import platform
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from nowwam.modules import Flux2Backbone, NowWAM

__all__ = ["SHAPES", "ModelShape", "PeakMemory", "build_model", "format_table", "machine", "median_seconds", "median_times",
           "saved_activation_bytes", "synchronize"]


@dataclass(frozen=True)
class ModelShape:
    """A FLUX.2-style NowWAM shape: backbone blocks / width, text features, visual token grid."""

    name: str
    double: int
    single: int
    heads: int
    head_dim: int
    text_dim: int
    text_len: int
    grid: tuple[int, int]
    mlp_ratio: float
    expert_width: int
    guidance_channels: int

    @property
    def width(self) -> int:
        return self.heads * self.head_dim

    @property
    def visual_tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    def with_blocks(self, double: int, single: int) -> "ModelShape":
        return ModelShape(self.name, double, single, self.heads, self.head_dim, self.text_dim, self.text_len,
                          self.grid, self.mlp_ratio, self.expert_width, self.guidance_channels)


SHAPES = {
    # the test-suite shape: seconds on a CPU
    "tiny": ModelShape("tiny", 2, 2, 2, 16, 48, 6, (2, 4), 2.0, 32, 32),
    # the real per-block width of FLUX.2-klein-4B (24 x 128 = 3072, text 7680, 128 text + 392 visual
    # tokens, authors' expert width 1024) with 1 + 1 blocks so that it fits a CPU's memory
    "width": ModelShape("width", 1, 1, 24, 128, 7680, 128, (14, 28), 3.0, 1024, 256),
    # the authors' pruned klein-4B: 5 double + 10 single blocks (GPU only)
    "klein4b": ModelShape("klein4b", 5, 10, 24, 128, 7680, 128, (14, 28), 3.0, 1024, 256),
}


def build_model(shape: ModelShape, *, head: str = "regression", head_kwargs: dict | None = None, device="cpu",
                dtype: torch.dtype = torch.float32) -> NowWAM:
    """A randomly initialised NowWAM of ``shape`` (random weights: no hub download)."""
    backbone = Flux2Backbone.tiny(
        num_layers=shape.double, num_single_layers=shape.single, num_attention_heads=shape.heads,
        attention_head_dim=shape.head_dim, joint_attention_dim=shape.text_dim, mlp_ratio=shape.mlp_ratio,
        axes_dims_rope=(shape.head_dim // 4,) * 4, timestep_guidance_channels=shape.guidance_channels,
    )
    model = NowWAM(backbone, expert_width=shape.expert_width, head=head, head_kwargs=head_kwargs)
    return model.to(device=device, dtype=dtype)


def synchronize(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


#: the clock of :func:`median_seconds`: ``"wall"``, or ``"cpu"`` (process CPU time) on a shared CPU machine
CLOCK = "wall"


def median_seconds(fn: Callable[[], object], *, warmup: int = 1, repeats: int = 3, device="cpu") -> float:
    """Median time of ``fn()`` over ``repeats`` calls after ``warmup`` calls, on the :data:`CLOCK`."""
    wall, cpu = median_times(fn, warmup=warmup, repeats=repeats, device=device)
    return cpu if CLOCK == "cpu" else wall


def median_times(fn: Callable[[], object], *, warmup: int = 1, repeats: int = 3, device="cpu") -> tuple[float, float]:
    """Median wall time and median CPU time (this process, all threads) of ``fn()`` after ``warmup`` calls.

    On a shared machine the CPU time is the steadier number: it does not
    count the time other processes hold the cores.
    """
    for _ in range(warmup):
        fn()
    synchronize(device)
    times, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(times), statistics.median(cpu)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakMemory:
    """Peak memory of a block: CUDA max allocated on a GPU, resident-set growth on a CPU.

    On a CPU a thread samples the process RSS every millisecond; the result is
    the peak above the RSS at entry (memory the allocator keeps from earlier
    work makes it an underestimate, never an overestimate).
    """

    def __init__(self, device) -> None:
        self.cuda = torch.device(device).type == "cuda"
        self.peak_bytes = 0

    def __enter__(self) -> "PeakMemory":
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self._base = 0
        else:
            self._base = _rss_bytes()
            self._peak = self._base
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.001):
            self._peak = max(self._peak, _rss_bytes())

    def __exit__(self, *exc) -> None:
        if self.cuda:
            torch.cuda.synchronize()
            self.peak_bytes = torch.cuda.max_memory_allocated()
        else:
            self._stop.set()
            self._thread.join()
            self.peak_bytes = max(self._peak, _rss_bytes()) - self._base

    @property
    def gib(self) -> float:
        return self.peak_bytes / 2**30

    @property
    def kind(self) -> str:
        return "CUDA max allocated" if self.cuda else "RSS growth"


def saved_activation_bytes(forward: Callable[[], torch.Tensor], parameters=()) -> int:
    """Bytes autograd saves for backward during ``forward()`` (distinct storages, ``parameters`` excluded).

    Device-independent and exact, unlike RSS: the activation part of a
    training step's peak memory (parameters, gradients and optimiser state
    come on top).
    """
    seen: dict[tuple, int] = {}
    weights = {p.untyped_storage().data_ptr() for p in parameters}

    def pack(t: torch.Tensor):
        try:
            storage = t.untyped_storage()
            if storage.data_ptr() not in weights:
                seen[(storage.data_ptr(), t.device)] = storage.nbytes()
        except (RuntimeError, NotImplementedError):  # tensor subclasses without storage
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = forward()
    del out
    return sum(seen.values())


def machine(device="cpu") -> str:
    """One line naming the machine a table ran on."""
    if torch.device(device).type == "cuda":
        what = torch.cuda.get_device_name(torch.device(device))
    else:
        what = f"{platform.processor() or platform.machine()} CPU, {os.cpu_count()} cores visible, " \
               f"{torch.get_num_threads()} torch threads"
    return f"{what}; torch {torch.__version__}; {platform.system()}"


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]], title: str | None = None) -> str:
    """A Markdown table (also readable as plain text)."""
    cells = [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(str(h)), *(len(r[i]) for r in cells)) if cells else len(str(h)) for i, h in enumerate(headers)]
    line = lambda values: "| " + " | ".join(str(v).ljust(w) for v, w in zip(values, widths)) + " |"  # noqa: E731
    out = [] if title is None else [title, ""]
    out += [line(headers), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(r) for r in cells]
    return "\n".join(out)


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)
