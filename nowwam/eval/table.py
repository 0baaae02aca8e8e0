"""Per-suite x per-category success table in the layout of the paper's Table 2."""
from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from nowwam.eval.benchmarks import BENCHMARKS, LIBERO, LIBERO_PLUS
from nowwam.eval.metric import count_episode, finish_cell, new_cell
from nowwam.safe_write import atomic_write

__all__ = ["CATEGORY_COLUMNS", "SUITE_ROWS", "cell_text", "format_table", "row_order", "save_table", "success_table",
           "table_columns", "table_rows"]

#: (category label in records, column header) in the paper's order: LIBERO-Plus's, defined once
CATEGORY_COLUMNS = LIBERO_PLUS.categories
#: the rows in the paper's order: LIBERO's suites, as its benchmark object lists them
SUITE_ROWS = tuple(LIBERO.suites)
_CLEAN = "clean"


def success_table(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{suite | "All": {column: {"n", "success", "sr", "errors"}, "errors": int}}`` from episode records.

    Episodes without a category count in a ``Clean`` column. ``Overall`` is the
    episode-weighted success rate of the row. An errored episode (the env or
    the simulator failed, the outcome is unknown) is never folded into a rate:
    ``n`` counts completed episodes, ``sr`` is successes over them, and
    ``errors`` counts the errored ones beside them (per cell and per row).
    A *skipped* task (a record with ``"skipped"``: not run, e.g. its asset
    files are missing, see :func:`nowwam.eval.records.skip_record`) counts in
    ``skipped`` only (the key is there when nonzero), and an episode run on
    stand-in assets (``"stand_in_assets": true``) in ``stand_in`` as well as in
    its rate.

    Examples:
        >>> recs = [{"suite": "libero_goal", "category": "camera", "success": True, "error": None},
        ...         {"suite": "libero_goal", "category": "camera", "success": False, "error": None},
        ...         {"suite": "libero_goal", "category": "camera", "success": False, "error": "MissingAssetsError"}]
        >>> success_table(recs)["All"]["Camera"]
        {'n': 2, 'success': 1, 'errors': 1, 'sr': 50.0}
    """
    known = {label for label, _ in CATEGORY_COLUMNS}
    headers = dict(CATEGORY_COLUMNS)
    table: dict[str, dict[str, Any]] = {}
    for record in records:
        category = record.get("category") or _CLEAN
        category = category.lower()
        if category not in known and category != _CLEAN:
            raise ValueError(f"unknown category {record.get('category')!r} in record {record.get('key')}; known: {sorted(known)}")
        column = headers.get(category, "Clean")
        for row in (record["suite"], "All"):
            for col in (column, "Overall"):
                count_episode(table.setdefault(row, {}).setdefault(col, new_cell()), record)
    for cells in table.values():
        for cell in cells.values():
            finish_cell(cell)
        cells["errors"] = cells["Overall"]["errors"]
        if cells["Overall"].get("skipped"):
            cells["skipped"] = cells["Overall"]["skipped"]
    return table


def cell_text(cell: dict[str, Any] | None) -> str:
    """One cell of the table as text: the rate over completed episodes, then ``(k err)``, ``(k skip)``, ``(k stand-in)``.

    Examples:
        >>> cell_text({"sr": 50.0, "errors": 0}), cell_text({"sr": None, "errors": 2}), cell_text(None)
        ('50.0', '- (2 err)', '-')
        >>> cell_text({"sr": None, "errors": 0, "skipped": 1142}), cell_text({"sr": 40.0, "errors": 0, "stand_in": 5})
        ('- (1142 skip)', '40.0 (5 stand-in)')
    """
    if cell is None:
        return "-"
    rate = "-" if cell["sr"] is None else f"{cell['sr']:.1f}"
    marks = [f"{cell[key]} {label}" for key, label in (("errors", "err"), ("skipped", "skip"), ("stand_in", "stand-in"))
             if cell.get(key)]
    return f"{rate} ({', '.join(marks)})" if marks else rate


def table_columns(table: dict[str, dict[str, Any]]) -> list[str]:
    """The category columns of :func:`success_table` in the paper's order (``Clean`` when present), then ``Overall``."""
    columns = [header for _, header in CATEGORY_COLUMNS]
    if any("Clean" in cells for cells in table.values()):
        columns.append("Clean")
    return columns + ["Overall"]


def row_order(table: dict[str, dict[str, Any]]) -> list[str]:
    """The rows of :func:`success_table`: the paper's suites, any other, then ``All``."""
    rows = [s for s in SUITE_ROWS if s in table] + sorted(r for r in table if r not in SUITE_ROWS and r != "All")
    return rows + (["All"] if "All" in table else [])


def table_rows(table: dict[str, dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of :func:`success_table` as text cells: what every rendering of the table shows.

    The text, markdown and HTML tables (:func:`format_table`, the run report) are all drawn from these.

    Examples:
        >>> recs = [{"suite": "libero_goal", "category": "camera", "success": False, "error": "boom"}]
        >>> header, rows = table_rows(success_table(recs))
        >>> dict(zip(header, rows[-1]))["Camera"], rows[-1][0]
        ('- (1 err)', 'All')
    """
    columns = table_columns(table)
    skips = any(cells.get("skipped") for cells in table.values())  # the column only when a task was skipped
    header = ["Suite", *columns, "n", "errors", *(["skipped"] if skips else [])]
    rows = []
    for row in row_order(table):
        cells = table[row]
        values = [cell_text(cells.get(c)) for c in columns]
        rows.append([row, *values, str(cells.get("Overall", {}).get("n", 0)), str(cells.get("errors", 0)),
                     *([str(cells.get("skipped", 0))] if skips else [])])
    return header, rows


def format_table(table: dict[str, dict[str, Any]], *, markdown: bool = False) -> str:
    """Render :func:`success_table` as text.

    A cell is the success rate over completed episodes (``-``: none completed),
    followed by ``(k err)`` when ``k`` of its episodes errored; ``n`` = completed
    episodes of the row, ``errors`` = errored ones.

    Examples:
        >>> recs = [{"suite": "libero_goal", "category": None, "success": True, "error": None}]
        >>> print(format_table(success_table(recs)).splitlines()[0].split())
        ['Suite', 'Camera', 'Robot', 'Lang.', 'Light', 'Bkg.', 'Noise', 'Layout', 'Clean', 'Overall', 'n', 'errors']
    """
    header, lines = table_rows(table)
    if markdown:
        out = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
        out += ["| " + " | ".join(line) + " |" for line in lines]
        return "\n".join(out)
    widths = [max(len(str(x)) for x in col) for col in zip(header, *lines)]
    fmt = lambda line: "  ".join(str(x).rjust(w) if i else str(x).ljust(w) for i, (x, w) in enumerate(zip(line, widths)))  # noqa: E731
    return "\n".join([fmt(header), *(fmt(line) for line in lines)])


def save_table(records: Iterable[dict[str, Any]], out_dir: str | os.PathLike, *, name: str = "success_table") -> dict[str, Path]:
    """Compute and save the table as ``.txt``, ``.md`` and ``.json``; returns the paths written.

    With records of a benchmark whose ``metric`` is ``"per_task"`` (RoboCasa) a per-task table is saved
    beside it (``<name>.by_task.{txt,md,json}``, the protocol's per-task rates); when any
    episode ran on stand-in assets, both tables say so and
    the per-task JSON has ``"stand_in_assets": true``. The text and markdown
    tables start with a ``Setup:`` line naming the protocol, precision and
    instruction mode of the episodes (:func:`nowwam.eval.task_table.setup_line`),
    then every caveat of :func:`nowwam.eval.task_table.result_notes`
    (stand-in episodes, a run that mixes LIBERO-Plus rollouts, per category the
    tasks skipped and the files they lack); ``<name>.notes.json`` has them, with the
    skipped files per category.
    """
    from nowwam.eval.task_table import (format_task_table, result_notes, setup_line, skipped_summary, stand_in_note,
                                        task_success_table)

    records = list(records)
    table = success_table(records)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    note = stand_in_note(records)
    notes = result_notes(records)  # stand-in assets, mixed LIBERO-Plus rollouts, skipped tasks and their files
    # the header names protocol, precision and instruction mode; then every caveat
    head = "".join(line + "\n" for line in [*filter(None, [setup_line(records)]), *notes])
    text = format_table(table)
    paths = {"txt": out_dir / f"{name}.txt", "md": out_dir / f"{name}.md", "json": out_dir / f"{name}.json"}
    # atomic, and never through a link planted in a results folder someone sent you
    atomic_write(paths["txt"], head + text + "\n")
    atomic_write(paths["md"], head + ("\n" if head else "") + format_table(table, markdown=True) + "\n")
    atomic_write(paths["json"], json.dumps(table, indent=2, sort_keys=True) + "\n")
    if notes:
        paths["notes"] = out_dir / f"{name}.notes.json"
        atomic_write(paths["notes"], json.dumps({"notes": notes, "skipped": skipped_summary(records)}, indent=2, sort_keys=True) + "\n")
    # a benchmark whose metric is one rate per task (RoboCasa) gets its per-task table beside this one
    per_task = [r for r in records if r.get("benchmark") in BENCHMARKS and BENCHMARKS[r["benchmark"]].metric == "per_task"]
    if per_task:
        by_task = task_success_table(per_task)
        task_text = format_task_table(by_task)
        for kind, body in (("txt", task_text), ("md", format_task_table(by_task, markdown=True))):
            paths[f"by_task_{kind}"] = out_dir / f"{name}.by_task.{kind}"
            atomic_write(paths[f"by_task_{kind}"], head + ("\n" if head and kind == "md" else "") + body + "\n")
        paths["by_task_json"] = out_dir / f"{name}.by_task.json"
        atomic_write(paths["by_task_json"], json.dumps({"stand_in_assets": note is not None, "tasks": by_task},
                                                       indent=2, sort_keys=True) + "\n")
    return paths
