"""The per-step metrics of a whole run, across resumes, as one CSV without duplicate steps.

A run killed after its last checkpoint has logged steps it will redo when it
resumes; :meth:`MetricsLog.truncate_after` drops those rows at resume, so the
file (and the loss curve drawn from it) holds each step once.
"""
from __future__ import annotations

import csv
import os
from pathlib import Path

__all__ = ["MetricsLog"]


class MetricsLog:
    """Append-only ``step,<metric>...`` CSV, truncated to the resumed step on resume.

    Examples:
        >>> import tempfile
        >>> log = MetricsLog(Path(tempfile.mkdtemp()) / "loss_curve.csv")
        >>> for s in (1, 2, 3):
        ...     log.append({"step": s, "loss": 1.0 / s})
        >>> log.truncate_after(2); log.append({"step": 3, "loss": 0.3})
        >>> [(r["step"], r["loss"]) for r in log.read()]
        [(1, 1.0), (2, 0.5), (3, 0.3)]
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._fields: list[str] | None = None

    def read(self) -> list[dict[str, float]]:
        """Rows in step order (a half-written last line from a kill is skipped)."""
        if not self.path.is_file():
            return []
        rows = []
        with open(self.path, newline="") as f:
            for raw in csv.DictReader(f):
                try:
                    row = {k: float(v) for k, v in raw.items() if k is not None and v not in (None, "")}
                    row["step"] = int(row["step"])
                except (KeyError, ValueError):
                    continue
                rows.append(row)
        return rows

    def truncate_after(self, step: int) -> None:
        """Keep the rows of steps ``<= step`` (one per step, the last written wins)."""
        by_step = {r["step"]: r for r in self.read() if r["step"] <= step}
        self._fields = None
        if not by_step:
            self.path.unlink(missing_ok=True)
            return
        rows = [by_step[s] for s in sorted(by_step)]
        fields = ["step"] + sorted({k for r in rows for k in r} - {"step"})
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fields)
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.path)
        self._fields = fields

    def append(self, metrics: dict[str, float]) -> None:
        if self._fields is None:
            if self.path.is_file() and self.path.stat().st_size:
                with open(self.path, newline="") as f:
                    self._fields = next(csv.reader(f), None)
            if not self._fields:
                self._fields = ["step"] + sorted(set(metrics) - {"step"})
                self.path.parent.mkdir(parents=True, exist_ok=True)
                with open(self.path, "w", newline="") as f:
                    csv.writer(f).writerow(self._fields)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([metrics.get(k, "") for k in self._fields])
