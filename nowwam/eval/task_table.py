"""Per-task success table (the RoboCasa protocol reports one rate per task) and result caveats."""
from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable
from typing import Any

from nowwam.eval.benchmarks import BENCHMARKS
from nowwam.eval.metric import count_episode, finish_cell, new_cell

__all__ = ["STAND_IN_NOTE", "format_task_table", "result_notes", "rollout_note", "setup_line", "skipped_notes",
           "skipped_summary", "stand_in_note", "task_success_table"]

STAND_IN_NOTE = ("NOTE: {n} of {total} episodes ran on nowwam STAND-IN RoboCasa assets (primitive objects, flat "
                 "textures, box fixtures); these scores are NOT comparable with published RoboCasa results.")
LIBEROPLUS_STAND_IN_NOTE = ("NOTE: {n} of {total} episodes ran on nowwam STAND-IN LIBERO-Plus assets (light scenes "
                            "derived from the base scene, flat textures, primitive objects; per category: {cats}); "
                            "these episodes are NOT comparable with published LIBERO-Plus results.")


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
        for row in (str(record["task"]), "All"):
            count_episode(table.setdefault(row, new_cell()), record, marks=False)
    for cell in table.values():
        finish_cell(cell)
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
    records = [r for r in records if not r.get("skipped")]
    stand_in = [r for r in records if r.get("stand_in_assets")]
    if not stand_in:
        return None
    if all(r.get("benchmark") == "liberoplus" for r in stand_in):
        cats = ", ".join(f"{c} {k}" for c, k in sorted(Counter(str(r.get("category")) for r in stand_in).items()))
        return LIBEROPLUS_STAND_IN_NOTE.format(n=len(stand_in), total=len(records), cats=cats)
    return STAND_IN_NOTE.format(n=len(stand_in), total=len(records))


def rollout_note(records: Iterable[dict[str, Any]]) -> str | None:
    """The caveat line when LIBERO-Plus episodes of one table ran under more than one rollout, else ``None``.

    Each LIBERO-Plus record says how its episode started (``liberoplus_rollout``,
    see :data:`nowwam.envs.liberoplus.ROLLOUTS`); a record without it predates
    the field and counts as ``"unrecorded"``.

    Examples:
        >>> rollout_note([{"benchmark": "liberoplus", "liberoplus_rollout": "stored_state"}]) is None
        True
        >>> rollout_note([{"benchmark": "liberoplus", "liberoplus_rollout": "stored_state"},
        ...               {"benchmark": "liberoplus", "liberoplus_rollout": "perturbed_robot"}])[:60]
        'NOTE: this run MIXES LIBERO-Plus rollouts (perturbed_robot 1'
    """
    runs = Counter(str(r.get("liberoplus_rollout") or "unrecorded") for r in records
                   if r.get("benchmark") == "liberoplus" and not r.get("skipped"))
    if len(runs) < 2:
        return None
    shown = ", ".join(f"{name} {n}" for name, n in sorted(runs.items()))
    return (f"NOTE: this run MIXES LIBERO-Plus rollouts ({shown}); robot-init episodes of different rollouts "
            "start differently, so its Robot cells are not one protocol.")


def _pattern(path: str) -> str:
    # one entry per family of files: the numbered variants of a light scene, a texture, an object
    return re.sub(r"\d+", "*", path)


def skipped_summary(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{category: {"skipped", "total", "missing": {file pattern: tasks}}}`` of the skipped tasks.

    ``total`` counts every record of the category (skipped or run); a missing
    file's digits become ``*`` so that the ~1,000 numbered light scenes show
    as one family.

    Examples:
        >>> recs = [{"category": "light", "skipped": "missing assets", "missing_files": ["scenes/lights/a_light_sync_modified_3.xml"]},
        ...         {"category": "light", "skipped": "missing assets", "missing_files": ["scenes/lights/a_light_sync_modified_7.xml"]},
        ...         {"category": "camera", "success": True}]
        >>> skipped_summary(recs)["light"]
        {'skipped': 2, 'total': 2, 'missing': {'scenes/lights/a_light_sync_modified_*.xml': 2}}
    """
    totals = Counter(str(r.get("category")) for r in records)
    out: dict[str, dict[str, Any]] = {}
    for record in records:
        if not record.get("skipped"):
            continue
        category = str(record.get("category"))
        entry = out.setdefault(category, {"skipped": 0, "total": totals[category], "missing": Counter()})
        entry["skipped"] += 1
        for pattern in sorted({_pattern(str(f)) for f in record.get("missing_files") or ()}):
            entry["missing"][pattern] += 1
    for entry in out.values():
        entry["missing"] = dict(entry["missing"].most_common())
    return out


def skipped_notes(records: Iterable[dict[str, Any]], *, show: int = 3) -> list[str]:
    """One line per category with skipped tasks: how many of how many, and the (most common) files they lack.

    Examples:
        >>> skipped_notes([{"category": "light", "skipped": "missing assets", "missing_files": ["x_1.xml"]}])
        ['SKIPPED light: 1 of 1 tasks not run (missing files: x_*.xml [1 tasks])']
    """
    lines = []
    for category, entry in skipped_summary(records).items():
        files = list(entry["missing"].items())
        shown = "; ".join(f"{pattern} [{n} tasks]" for pattern, n in files[:show])
        more = f"; and {len(files) - show} more file families" if len(files) > show else ""
        why = f"missing files: {shown}{more}" if files else "no file named"
        lines.append(f"SKIPPED {category}: {entry['skipped']} of {entry['total']} tasks not run ({why})")
    return lines


def _protocol_name(options: dict[str, Any]) -> str:
    from nowwam.envs.protocol import EVAL_PROTOCOLS

    for name, protocol in EVAL_PROTOCOLS.items():
        if options.get("settle_steps") == protocol["settle_steps"] and options.get("max_steps") == protocol["max_steps"]:
            return name
    return f"custom (settle {options.get('settle_steps')}, max_steps {options.get('max_steps')})"


def setup_line(records: Iterable[dict[str, Any]]) -> str | None:
    """The table's header line: the protocol, precision and instruction mode its episodes ran under.

    Read from each record's ``setup`` (protocol: ``own`` for a benchmark with its own episode, RoboCasa;
    ``precision``: a policy folder's actor; ``n/a`` for other policies; instructions: LIBERO-Plus's ``task_string``, ``task`` for the benchmarks without a
    choice). A table mixing values says ``MIXED``, so two tables are never compared blind.

    Examples:
        >>> rec = {"setup": {"env_options": {"settle_steps": 30, "max_steps": "long", "task_string": "verbatim"},
        ...                  "precision": "bf16_fp32_residual"}}
        >>> setup_line([rec])
        'Setup: protocol long | precision bf16_fp32_residual | instructions verbatim'
    """
    seen: dict[str, Counter] = {"protocol": Counter(), "precision": Counter(), "instructions": Counter()}
    for record in records:
        setup = record.get("setup")
        if not isinstance(setup, dict) or record.get("skipped"):
            continue
        options = setup.get("env_options") or {}
        own = record.get("benchmark") in BENCHMARKS and not BENCHMARKS[record["benchmark"]].protocols
        seen["protocol"]["own" if own else _protocol_name(options)] += 1  # RoboCasa: its own episode
        seen["precision"][str(setup.get("precision") or "n/a")] += 1
        seen["instructions"][str(options.get("task_string") or "task")] += 1
    if not seen["protocol"]:
        return None
    shown = [f"{name} {next(iter(c))}" if len(c) == 1 else
             f"{name} MIXED ({', '.join(f'{v} {n}' for v, n in sorted(c.items()))})" for name, c in seen.items()]
    return "Setup: " + " | ".join(shown)


def result_notes(records: Iterable[dict[str, Any]]) -> list[str]:
    """Every caveat a table of ``records`` must carry: stand-in assets, mixed rollouts, skipped tasks."""
    records = list(records)
    return [n for n in (stand_in_note(records), rollout_note(records)) if n] + skipped_notes(records)
