"""One metrics sink per run: every step's training metrics and every evaluation, across resumes, once.

:class:`MetricsSink` is where the trainer sends what it measures. It writes
two CSV files in the run folder (rank 0 only) and forwards to an optional
TorchRL logger (``CSVLogger``, ``TensorboardLogger``, ``WandbLogger``), its
one other consumer:

* ``loss_curve.csv``: ``step,<metric>...``, one row per optimisation step;
* ``eval_curve.csv``: ``step,<metric>...``, one row per periodic evaluation.

A run killed after its last checkpoint has logged steps it will redo when it
resumes; :meth:`MetricsSink.truncate_after` drops those rows at resume, so
the files (and the curves drawn from them by
:func:`nowwam.viz.train_plots.plot_training` and the tutorial) hold each step
once. :func:`read_metrics` is what both plotters read.
"""
from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any

from nowwam.safe_write import atomic_write, open_append

__all__ = ["MetricsSink", "read_metrics", "TRAIN_FILE", "EVAL_FILE"]

TRAIN_FILE = "loss_curve.csv"
EVAL_FILE = "eval_curve.csv"


class _Table:
    """An append-only ``step,<metric>...`` CSV; the columns are fixed by its first row."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fields: list[str] | None = None

    def read(self, strict: bool = False) -> list[dict[str, float]]:
        """The rows; a malformed one is skipped, or with ``strict`` (but for the last line) raises naming it."""
        if not self.path.is_file():
            return []
        rows, bad = [], None
        with open(self.path, newline="") as f:
            reader = csv.DictReader(f)
            for raw in reader:
                if bad is not None:  # a malformed line before the last: the file is corrupt
                    raise ValueError(bad)
                try:
                    row = {k: float(v) for k, v in raw.items() if k is not None and v not in (None, "")}
                    row["step"] = int(row["step"])
                except (KeyError, ValueError, TypeError) as err:  # a half-written last line from a kill
                    if strict:
                        bad = (f"{self.path}:{reader.line_num}: corrupt metrics line ({err!r}); "
                               "expected step,<metric>...")
                    continue
                rows.append(row)
        return rows

    def truncate_after(self, step: int) -> None:
        by_step = {r["step"]: r for r in self.read() if r["step"] <= step}  # one per step, the last written wins
        self._fields = None
        if not by_step:
            self.path.unlink(missing_ok=True)
            return
        rows = [by_step[s] for s in sorted(by_step)]
        fields = ["step"] + sorted({k for r in rows for k in r} - {"step"})
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fields)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write(self.path, text.getvalue())
        self._fields = fields

    def append(self, row: dict[str, float]) -> None:
        if self._fields is None:
            if self.path.is_file() and self.path.stat().st_size:
                with open(self.path, newline="") as f:
                    self._fields = next(csv.reader(f), None)
            if not self._fields:
                self._fields = ["step"] + sorted(set(row) - {"step"})
                self._write_row(self._fields)
        self._write_row([row.get(k, "") for k in self._fields])

    def _write_row(self, values: list[Any]) -> None:
        with open_append(self.path) as f:  # never through a link planted at the file's name
            csv.writer(f).writerow(values)


class MetricsSink:
    """The run's metrics: ``loss_curve.csv``, ``eval_curve.csv`` and an optional TorchRL logger.

    Args:
        run_dir: the run folder.
        logger: a TorchRL logger, sent ``train/<metric>`` every ``log_every``
            steps (and at the final step) and ``eval/<metric>`` at every
            evaluation.
        log_every: the logger's cadence in steps.
        enabled: False on the ranks that do not write (all but rank 0); they
            can still read.

    Examples:
        >>> import tempfile
        >>> sink = MetricsSink(tempfile.mkdtemp())
        >>> for s in (1, 2, 3):
        ...     sink.log_train({"step": s, "loss": 1.0 / s})
        >>> sink.log_eval(2, {"success_rate": 0.5})
        >>> sink.truncate_after(2); sink.log_train({"step": 3, "loss": 0.3})
        >>> [(r["step"], r["loss"]) for r in sink.read()]
        [(1, 1.0), (2, 0.5), (3, 0.3)]
        >>> read_metrics(sink.run_dir)["eval/success_rate"]
        ([2], [0.5])
    """

    def __init__(self, run_dir: str | os.PathLike, *, logger: Any = None, log_every: int = 1,
                 enabled: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.logger = logger if enabled else None
        self.log_every = max(1, int(log_every))
        self.enabled = enabled
        self._train = _Table(self.run_dir / TRAIN_FILE)
        self._eval = _Table(self.run_dir / EVAL_FILE)

    @property
    def path(self) -> Path:
        """``loss_curve.csv``."""
        return self._train.path

    def read(self) -> list[dict[str, float]]:
        """The training rows in step order (``{"step": k, "loss": ..., ...}``)."""
        return self._train.read()

    def read_eval(self) -> list[dict[str, float]]:
        """The evaluation rows in step order."""
        return self._eval.read()

    def truncate_after(self, step: int) -> None:
        """Keep the rows of steps ``<= step`` (a resume from ``step`` redoes the later ones)."""
        if self.enabled:
            self._train.truncate_after(step)
            self._eval.truncate_after(step)

    def log_train(self, metrics: dict[str, float], *, final: bool = False) -> None:
        """One step's metrics (``metrics["step"]`` is the step); ``final`` forces the logger write."""
        if not self.enabled:
            return
        self._train.append(metrics)
        step = int(metrics["step"])
        if self.logger is not None and (step % self.log_every == 0 or final):
            for k, v in metrics.items():
                if k != "step":
                    self.logger.log_scalar(f"train/{k}", v, step=step)

    def log_eval(self, step: int, results: dict[str, float]) -> None:
        """One evaluation's results at ``step``."""
        if not self.enabled:
            return
        results = {k: float(v) for k, v in results.items()}
        if results:
            self._eval.append({"step": step, **results})
        if self.logger is not None:
            for k, v in results.items():
                self.logger.log_scalar(f"eval/{k}", v, step=step)


def read_metrics(run_dir: str | os.PathLike) -> dict[str, tuple[list[int], list[float]]]:
    """``{"train/loss": (steps, values), ..., "eval/success_rate": ...}`` from a run folder's sink files.

    Empty when the folder holds neither file. A half-written last line (a
    kill) is skipped; a malformed line before it raises a ``ValueError``
    naming the file and line.
    """
    out: dict[str, tuple[list[int], list[float]]] = {}
    for prefix, name in (("train", TRAIN_FILE), ("eval", EVAL_FILE)):
        for row in _Table(Path(run_dir) / name).read(strict=True):
            for k, v in row.items():
                if k != "step":
                    steps, values = out.setdefault(f"{prefix}/{k}", ([], []))
                    steps.append(row["step"])
                    values.append(v)
    return out
