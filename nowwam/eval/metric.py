"""The one success counter: how episode records add up to a rate (every table and summary counts with it).

An errored episode (the env or the simulator failed, the outcome is unknown)
is never folded into a rate: ``n`` counts completed episodes, ``sr`` is
successes over them, ``errors`` counts the errored ones beside them. A
skipped task (not run, see :func:`nowwam.eval.records.skip_record`) counts in
``skipped`` only, and an episode on stand-in assets in ``stand_in`` as well as
in its rate.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["count_episode", "finish_cell", "new_cell", "success_rate"]


def new_cell() -> dict[str, Any]:
    """An empty count."""
    return {"n": 0, "success": 0, "errors": 0}


def count_episode(cell: dict[str, Any], record: Mapping[str, Any], *, marks: bool = True) -> None:
    """Add one record to ``cell`` (``marks=False``: skipped / stand-in are not tallied apart).

    Examples:
        >>> cell = new_cell()
        >>> for r in ({"success": True, "error": None}, {"success": True, "error": "boom"}):
        ...     count_episode(cell, r)
        >>> finish_cell(cell)
        {'n': 1, 'success': 1, 'errors': 1, 'sr': 100.0}
    """
    if marks and record.get("skipped"):
        cell["skipped"] = cell.get("skipped", 0) + 1
        return
    if marks and record.get("stand_in_assets"):
        cell["stand_in"] = cell.get("stand_in", 0) + 1
    if record.get("error"):
        cell["errors"] += 1
    else:
        cell["n"] += 1
        cell["success"] += int(bool(record.get("success")))


def finish_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """Set ``cell["sr"]``, the success rate in percent over completed episodes (``None``: none completed)."""
    cell["sr"] = round(100.0 * cell["success"] / cell["n"], 1) if cell["n"] else None
    return cell


def success_rate(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """One count over ``records``.

    Examples:
        >>> success_rate([{"success": True, "error": None}, {"success": False, "error": None}])["sr"]
        50.0
    """
    cell = new_cell()
    for record in records:
        count_episode(cell, record)
    return finish_cell(cell)
