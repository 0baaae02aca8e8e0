"""Per-task success table (the RoboCasa protocol reports one rate per task) and result caveats."""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = ["STAND_IN_NOTE", "format_task_table", "stand_in_note", "task_success_table"]

STAND_IN_NOTE = ("NOTE: {n} of {total} episodes ran on nowwam STAND-IN RoboCasa assets (primitive objects, flat "
                 "textures, box fixtures); these scores are NOT comparable with published RoboCasa results.")


def task_success_table(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{task | "All": {"n", "success", "errors", "sr"}}``; errored episodes are counted apart, never as failures.

    Examples:
        >>> recs = [{"task": "A", "success": True, "error": None}, {"task": "A", "success": False, "error": None},
        ...         {"task": "B", "success": False, "error": "boom"}]
        >>> t = task_success_table(recs)
        >>> t["A"]["sr"], t["B"], t["All"]["n"]
        (50.0, {'n': 0, 'success': 0, 'errors': 1, 'sr': None}, 2)
    """
    table: dict[str, dict[str, Any]] = {}
    for record in records:
        error = bool(record.get("error"))
        for row in (str(record["task"]), "All"):
            cell = table.setdefault(row, {"n": 0, "success": 0, "errors": 0})
            if error:
                cell["errors"] += 1
            else:
                cell["n"] += 1
                cell["success"] += int(bool(record.get("success")))
    for cell in table.values():
        cell["sr"] = round(100.0 * cell["success"] / cell["n"], 1) if cell["n"] else None
    if "All" in table:
        table["All"] = table.pop("All")  # last row
    return table


def format_task_table(table: dict[str, dict[str, Any]], *, markdown: bool = False) -> str:
    """Render :func:`task_success_table` as text or markdown.

    Examples:
        >>> print(format_task_table(task_success_table([{"task": "A", "success": True, "error": None}])))
        Task  Success  n  errors
        A       100.0  1       0
        All     100.0  1       0
    """
    header = ["Task", "Success", "n", "errors"]
    lines = [[row, "-" if c["sr"] is None else f"{c['sr']:.1f}", str(c["n"]), str(c["errors"])] for row, c in table.items()]
    if markdown:
        return "\n".join(["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * 4) + "|"]
                         + ["| " + " | ".join(line) + " |" for line in lines])
    widths = [max(len(x) for x in col) for col in zip(header, *lines)]
    fmt = lambda line: "  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(line, widths)))  # noqa: E731
    return "\n".join([fmt(header), *(fmt(line) for line in lines)])


def stand_in_note(records: Iterable[dict[str, Any]]) -> str | None:
    """The caveat line when any record ran on stand-in assets, else ``None``.

    Examples:
        >>> stand_in_note([{"stand_in_assets": True}, {"stand_in_assets": False}])[:35]
        'NOTE: 1 of 2 episodes ran on nowwam'
        >>> stand_in_note([{"success": True}]) is None
        True
    """
    records = list(records)
    n = sum(1 for r in records if r.get("stand_in_assets"))
    return STAND_IN_NOTE.format(n=n, total=len(records)) if n else None
