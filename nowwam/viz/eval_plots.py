"""Plots of the evaluation harness's JSONL records.

* success per suite x category as grouped bars, in the layout of the paper's
  Table 2 (one group per category column, one bar per suite row),
* success against perturbation level (LIBERO-Plus levels / severities, the
  offline perturbations' ``level``),
* episode-length histograms, successes against failures.

:func:`save_eval_plots` writes them as PNGs beside the success table;
:func:`save_report` writes the table (:func:`nowwam.eval.save_table`) and them.
"""
from __future__ import annotations

import io
import json
import logging
import os
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

from nowwam.eval.records import read_records
from nowwam.eval.table import row_order, save_table, success_table, table_columns
from nowwam.safe_write import atomic_write

__all__ = ["load_records", "perturbation_level", "plot_episode_lengths", "plot_success_table",
           "plot_success_vs_level", "save_eval_plots", "save_report"]

log = logging.getLogger(__name__)

_NEEDED = ("suite", "success", "steps")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def load_records(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a records ``.jsonl``; a missing, empty, corrupt or field-less file raises a clear error.

    Examples:
        >>> load_records("/nonexistent/eval_records.jsonl")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no evaluation records at /nonexistent/eval_records.jsonl (expected the harness's JSONL file)
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no evaluation records at {path} (expected the harness's JSONL file)")
    records = read_records(path)  # raises ValueError naming the corrupt line
    if not records:
        raise ValueError(f"{path} holds no complete evaluation record")
    for number, record in enumerate(records, 1):
        if not isinstance(record, dict):
            raise ValueError(f"{path}: record {number} is a {type(record).__name__}, not a JSON object")
        missing = [k for k in _NEEDED if k not in record]
        if missing:
            raise ValueError(f"{path}: record {number} ({record.get('key', '?')}) lacks fields {missing}")
    return records


def perturbation_level(record: dict[str, Any]) -> int | None:
    """The record's perturbation level, if it has one.

    Read from a ``level`` field, else the offline perturbations in the task
    options (the part of ``key`` after the first ``/{``; the highest level),
    else a LIBERO-Plus task name (noise severity 1-10, layout level 1-5).

    Examples:
        >>> perturbation_level({"key": 'libero/libero_goal/0/camera/0/1/{"perturbations":[{"level":3,"type":"camera"}]}'})
        3
        >>> perturbation_level({"task": "put_the_bowl_on_the_plate_level2_sample1", "benchmark": "libero_plus"})
        2
    """
    if record.get("level") is not None:
        return int(record["level"])
    key = str(record.get("key", ""))
    if "/{" in key:
        try:
            options = json.loads(key[key.index("/{") + 1 :])
        except json.JSONDecodeError:
            options = {}
        levels = [p.get("level") for p in options.get("perturbations", []) if isinstance(p, dict)]
        levels = [int(x) for x in levels if x is not None]
        if levels:
            return max(levels)
    if "plus" in str(record.get("benchmark", "")).lower() and record.get("task"):
        from nowwam.envs.liberoplus import classify_task_name

        try:
            _, _, params = classify_task_name(str(record["task"]))
        except ValueError:
            return None
        level = params.get("severity", params.get("level"))
        return None if level is None else int(level)
    return None


def plot_success_table(records: Sequence[dict[str, Any]], path: str | os.PathLike) -> Path:
    """Grouped bars: one group per Table-2 column (categories, Clean, Overall), one bar per suite."""
    plt = _plt()
    table = success_table(records)
    columns = [c for c in table_columns(table) if any(c in cells for cells in table.values())]
    rows = row_order(table)
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(columns) + 1.5), 3.6))
    for i, row in enumerate(rows):
        xs = [j + (i - (len(rows) - 1) / 2) * width for j in range(len(columns))]
        # a cell whose episodes all errored has no rate (sr None): draw no bar, label it with its errors
        values = [(table[row][c]["sr"] or 0.0) if c in table[row] else 0.0 for c in columns]
        bars = ax.bar(xs, values, width, label=row, hatch="//" if row == "All" else None,
                      edgecolor="black" if row == "All" else None, linewidth=0.5)
        for bar, c in zip(bars, columns):
            if c in table[row]:
                cell = table[row][c]
                label = f"{cell['n']}" + (f"+{cell['errors']}err" if cell.get("errors") else "")
                ax.annotate(label, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                            ha="center", va="bottom", fontsize=6, color="dimgray")
    ax.set_xticks(range(len(columns)), columns)
    ax.set_ylim(0, 109)
    ax.set_ylabel("success rate (%)")
    ax.set_title("Success per suite x category (numbers: completed episodes + errored)", fontsize=10)
    ax.legend(fontsize=7, ncol=min(len(rows), 3), loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return _save(fig, path)


def plot_success_vs_level(records: Sequence[dict[str, Any]], path: str | os.PathLike) -> Path | None:
    """Success rate against perturbation level, one line per category; None when no record has a level."""
    stats: dict[str, dict[int, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for record in records:
        level = perturbation_level(record)
        if level is None:
            continue
        cell = stats[record.get("category") or "perturbed"][level]
        cell[0] += int(bool(record.get("success")) and not record.get("error"))
        cell[1] += 1
    if not stats:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    for category in sorted(stats):
        levels = sorted(stats[category])
        rates = [100.0 * stats[category][lv][0] / stats[category][lv][1] for lv in levels]
        ax.plot(levels, rates, marker="o", label=category)
        for lv, rate in zip(levels, rates):
            ax.annotate(str(stats[category][lv][1]), (lv, rate), fontsize=6, color="dimgray",
                        textcoords="offset points", xytext=(3, 3))
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("perturbation level")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.set_title("Success vs perturbation level (numbers: episodes)", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_episode_lengths(records: Sequence[dict[str, Any]], path: str | os.PathLike, bins: int = 20) -> Path:
    """Histograms of episode length (env steps) for successes and failures (errored episodes left out)."""
    plt = _plt()
    ok = [int(r["steps"]) for r in records if not r.get("error") and r.get("success")]
    failed = [int(r["steps"]) for r in records if not r.get("error") and not r.get("success")]
    errors = sum(1 for r in records if r.get("error"))
    fig, ax = plt.subplots(figsize=(5.0, 3.2))
    every = ok + failed
    edges = bins
    if every:
        lo, hi = min(every), max(every)
        edges = [lo + (hi - lo + 1) * i / bins for i in range(bins + 1)]
    ax.hist([ok, failed], bins=edges, label=[f"success ({len(ok)})", f"failure ({len(failed)})"],
            color=["tab:green", "tab:red"], stacked=False)
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("episode length (env steps)")
    ax.set_ylabel("episodes")
    ax.set_title("Episode lengths" + (f" ({errors} errored episodes not shown)" if errors else ""), fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    # rendered in memory, then written atomically: never through a link planted in the folder
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=120)
    finally:
        _plt().close(fig)
    return atomic_write(path, buffer.getvalue())


def save_eval_plots(records: str | os.PathLike | Sequence[dict[str, Any]], out_dir: str | os.PathLike,
                    prefix: str = "eval_") -> dict[str, Path]:
    """Write ``eval_success.png``, ``eval_episode_lengths.png`` and (with levels) ``eval_success_vs_level.png``."""
    if isinstance(records, (str, os.PathLike)):
        records = load_records(records)
    out_dir = Path(out_dir)
    paths = {
        "success": plot_success_table(records, out_dir / f"{prefix}success.png"),
        "episode_lengths": plot_episode_lengths(records, out_dir / f"{prefix}episode_lengths.png"),
    }
    by_level = plot_success_vs_level(records, out_dir / f"{prefix}success_vs_level.png")
    if by_level is not None:
        paths["success_vs_level"] = by_level
    return paths


def save_report(records: Sequence[dict[str, Any]], out_dir: str | os.PathLike, *,
                name: str = "success_table") -> dict[str, Path]:
    """The harness's success table (:func:`nowwam.eval.save_table`) and the evaluation plots beside it.

    What the tutorials write at the end of an evaluation (``python -m nowwam.eval``
    writes the table; ``python -m nowwam.viz plots`` draws the plots). Without
    matplotlib the table is still written and a warning says why there are no plots.

    Returns:
        Every file written, by kind (``txt``, ``md``, ``json``, ``success``, ...).

    Examples:
        >>> import tempfile
        >>> recs = [{"suite": "libero_goal", "category": None, "success": True, "error": None, "steps": 3}]
        >>> sorted(save_report(recs, tempfile.mkdtemp()))
        ['episode_lengths', 'json', 'md', 'success', 'txt']
    """
    records = list(records)
    paths = save_table(records, out_dir, name=name)
    try:
        import matplotlib  # noqa: F401
    except ImportError as err:
        log.warning("no evaluation plots beside %s (%s); install matplotlib for them", paths["txt"], err)
        return paths
    prefix = "eval_" if name == "success_table" else f"eval_{name.removeprefix('success_table.')}_"
    paths.update(save_eval_plots(records, out_dir, prefix=prefix))
    return paths
