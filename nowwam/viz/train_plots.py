"""Training curves from a run folder's metrics sink.

The trainer's :class:`~nowwam.training.metrics_log.MetricsSink` writes
``RUN/loss_curve.csv`` (every step: ``loss``, ``action_mse``, ``denoise_mse``,
``lr``, ...) and, when the periodic evaluation ran, ``RUN/eval_curve.csv``
(``success_rate``); :func:`~nowwam.training.metrics_log.read_metrics` reads
them, as the tutorial's ``loss_curve.png`` does. Runs without those files
(older ones) are read from TorchRL ``CSVLogger`` output instead
(``RUN/logs/<exp>/scalars/{train,eval}/<metric>.csv``, one ``step,value`` file
per scalar).
"""
from __future__ import annotations

import io
import math
import os
from pathlib import Path

from nowwam.safe_write import atomic_write
from nowwam.training.metrics_log import read_metrics

__all__ = ["find_scalars", "plot_training", "read_scalar_csv", "smooth"]


def read_scalar_csv(path: str | os.PathLike) -> tuple[list[int], list[float]]:
    """``(steps, values)`` of one ``step,value`` CSV; a malformed line raises a ValueError naming it."""
    steps, values = [], []
    path = Path(path)
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            if len(parts) != 2:
                raise ValueError(f"{len(parts)} fields")
            steps.append(int(float(parts[0])))
            values.append(float(parts[1]))
        except ValueError as err:
            raise ValueError(f"{path}:{number}: corrupt scalar line {line!r} ({err}); expected 'step,value'") from err
    return steps, values


def find_scalars(run_dir: str | os.PathLike) -> dict[str, tuple[list[int], list[float]]]:
    """All logged scalars of a run, ``{"train/loss": (steps, values), ...}``; raises if there are none."""
    run_dir = Path(run_dir)
    sink = read_metrics(run_dir) if run_dir.is_dir() else {}
    if sink:  # the trainer's own files: the whole run, across resumes
        return sink
    # the run folder, its logs/ folder or one experiment's folder
    roots = sorted(run_dir.glob("logs/*/scalars")) or sorted(run_dir.glob("*/scalars")) or sorted(run_dir.glob("scalars"))
    if not roots:
        raise FileNotFoundError(
            f"no training logs under {run_dir} (expected the trainer's {run_dir}/loss_curve.csv, or CSVLogger output "
            f"at {run_dir}/logs/<exp>/scalars/*/*.csv)"
        )
    out = {}
    for root in roots:
        for csv in sorted(root.rglob("*.csv")):
            name = csv.relative_to(root).with_suffix("").as_posix()
            out[name] = read_scalar_csv(csv)
    if not out:
        raise FileNotFoundError(f"the training log folders {[str(r) for r in roots]} hold no scalar CSV file")
    return out


def smooth(values: list[float], weight: float = 0.9) -> list[float]:
    """Bias-corrected exponential moving average (TensorBoard-style smoothing).

    Examples:
        >>> [round(v, 3) for v in smooth([1.0, 1.0, 0.0], 0.5)]
        [1.0, 1.0, 0.429]
    """
    out, acc, norm = [], 0.0, 0.0
    for v in values:
        acc = weight * acc + (1 - weight) * v
        norm = weight * norm + (1 - weight)
        out.append(acc / norm)
    return out


def plot_training(run_dir: str | os.PathLike, path: str | os.PathLike | None = None, weight: float = 0.9) -> Path:
    """Loss terms (raw and smoothed), learning rate and periodic eval success over steps, one PNG.

    Writes ``RUN/training_curves.png`` by default. The figure is rendered in
    memory and written with :func:`~nowwam.safe_write.atomic_write` (``savefig``
    to a path follows a link planted at its name): a link there is replaced
    when it stays inside the run folder (or, for ``path``, the folder it is
    written in) and refused when it leads out of it.

    Raises:
        FileNotFoundError: the run has no training logs.
        ValueError: the logs hold nothing to plot.
        nowwam.safe_write.UnsafePathError: the PNG's name is a link out of its folder.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = find_scalars(run_dir)
    losses = {k: v for k, v in scalars.items() if k.startswith("train/") and ("loss" in k or "mse" in k)}
    lr = {k: v for k, v in scalars.items() if k.split("/")[-1] in ("lr", "learning_rate")}
    evals = {k: v for k, v in scalars.items() if k.startswith("eval/")}
    panels = [p for p in (("losses", losses), ("learning rate", lr), ("evaluation", evals)) if p[1]]
    if not panels:
        raise ValueError(f"{run_dir}: the logs hold no loss, learning-rate or eval scalar (found {sorted(scalars)})")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.4), squeeze=False)
    for ax, (title, series) in zip(axes[0], panels):
        for i, (name, (steps, values)) in enumerate(sorted(series.items())):
            color = f"C{i}"
            label = name.split("/", 1)[-1]
            if title == "losses":
                ax.plot(steps, values, color=color, alpha=0.3, lw=0.8)
                ax.plot(steps, smooth(values, weight), color=color, lw=1.5, label=f"{label} (smoothed)")
            elif title == "evaluation":
                ax.plot(steps, [100 * v if "success" in name else v for v in values], marker="o", color=color,
                        label=label + (" (%)" if "success" in name else ""))
            else:
                ax.plot(steps, values, color=color, label=label)
        if title == "losses" and all(v > 0 for _, vs in series.values() for v in vs if math.isfinite(v)):
            ax.set_yscale("log")
        if title == "evaluation" and all("success" in name for name in series):
            ax.set_ylim(-5, 105)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=120)
    finally:
        plt.close(fig)
    if path is None:
        return atomic_write(Path(run_dir) / "training_curves.png", buffer.getvalue(), root=run_dir)
    return atomic_write(path, buffer.getvalue())
