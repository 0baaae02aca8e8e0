"""Crash-safe JSON-lines episode log.

One line per finished episode. Each line is written with a single
``os.write`` on an ``O_APPEND`` descriptor and ``fsync``-ed, so a crash leaves
at most one partial *last* line; :class:`EpisodeLog` drops such a tail on
open, which is what makes resuming safe after ``SIGKILL``.

An episode re-run (``retry_errors``, a changed setup) appends a new line under
the same key; readers keep the *last* record of each key, so a table rebuilt
from the file never counts an episode twice.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from nowwam.safe_write import UnsafePathError, open_append

__all__ = ["EpisodeLog", "episode_record", "latest_per_key", "read_records", "skip_record"]

REQUIRED_FIELDS = ("key", "suite", "task", "category", "seed", "success", "steps", "time_s", "error")


def episode_record(task, **fields: Any) -> dict[str, Any]:
    """The one builder of an episode's record: what defines the episode, its outcome fields, then ``fields``.

    A run episode, a lost one (its worker died) and a skipped task all start here, so every record has
    the same fields in the same order.

    Args:
        task: the :class:`~nowwam.eval.tasks.EvalTask`.
        **fields: outcome fields to set (``success``, ``steps``, ``time_s``, ``error``, ...) or to add.

    Examples:
        >>> from nowwam.eval.tasks import EvalTask
        >>> r = episode_record(EvalTask("libero_goal", 3, episode=7), error="boom")
        >>> r["key"], r["success"], r["error"]
        ('libero/libero_goal/3/-/7/0', False, 'boom')
    """
    return {"key": task.key, "benchmark": task.benchmark, "suite": task.suite, "task": task.name or str(task.task_id),
            "task_id": task.task_id, "category": task.category, "episode": task.episode, "seed": task.seed,
            "success": False, "steps": 0, "time_s": 0.0, "error": None, "instruction": None, **fields}


def skip_record(task, reason: str, missing_files=()) -> dict[str, Any]:
    """The record of a task that was *not run* (e.g. its asset files are missing).

    Tables count it as skipped (never as a failure or an error) and name the
    files it lacks (:func:`nowwam.eval.task_table.skipped_notes`).

    Args:
        task: the :class:`~nowwam.eval.tasks.EvalTask`.
        reason: why it was not run.
        missing_files: the files it lacks (paths relative to the asset root).

    Examples:
        >>> from nowwam.eval.tasks import EvalTask
        >>> r = skip_record(EvalTask("libero_goal", 3, benchmark="liberoplus", name="t_light_2", category="light"),
        ...                 "missing assets", ["scenes/lights/t_light_sync_modified_2.xml"])
        >>> r["skipped"], r["error"], r["success"]
        ('missing assets', None, False)
    """
    return episode_record(task, skipped=str(reason), missing_files=[str(f) for f in missing_files])


def read_records(path: str | os.PathLike, *, latest: bool = True) -> list[dict[str, Any]]:
    """The complete records of a log (a truncated last line is ignored).

    Args:
        path: the ``.jsonl`` log.
        latest: keep only the last record of each key (in the order keys first
            appeared); ``False`` returns every line, re-runs included.

    Examples:
        >>> read_records("/nonexistent.jsonl")
        []
        >>> import json, tempfile
        >>> path = tempfile.mkdtemp() + "/r.jsonl"
        >>> with open(path, "w") as f:
        ...     _ = f.write(json.dumps({"key": "a", "error": "boom"}) + chr(10) + json.dumps({"key": "a", "error": None}) + chr(10))
        >>> [r["error"] for r in read_records(path)], len(read_records(path, latest=False))
        ([None], 2)
    """
    path = Path(path)
    if not path.exists():
        return []
    out = []
    with open(path, "rb") as stream:
        data = stream.read()
    lines = data.split(b"\n")
    # everything after the last newline is an unfinished write
    for number, line in enumerate(lines[:-1], 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{number}: corrupt record ({err}); fix or remove that line") from err
    return latest_per_key(out) if latest else out


def latest_per_key(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The last record of each ``key``, in the order the keys first appear.

    Examples:
        >>> latest_per_key([{"key": "a", "v": 1}, {"key": "b", "v": 2}, {"key": "a", "v": 3}])
        [{'key': 'a', 'v': 3}, {'key': 'b', 'v': 2}]
    """
    by_key: dict[str, dict[str, Any]] = {}
    for record in records:
        by_key[record.get("key")] = record  # a dict keeps a key's first position when its value is replaced
    return list(by_key.values())


class EpisodeLog:
    """Append-only JSONL log of episodes, resumable after a crash.

    Args:
        path: the ``.jsonl`` file (created with its parent folders).

    Examples:
        >>> import tempfile
        >>> log = EpisodeLog(tempfile.mkdtemp() + "/r.jsonl")
        >>> log.append({"key": "a", "suite": "s", "task": "t", "category": None, "seed": 0,
        ...             "success": True, "steps": 3, "time_s": 0.1, "error": None})
        >>> log.done_keys()
        {'a'}
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if self.path.is_symlink():
            # a results folder someone sent you: appending (or truncating a partial tail) through a
            # planted link would write a file of yours elsewhere
            raise UnsafePathError(f"refusing the results file {self.path}: it is a symlink (to {self.path.resolve()}); "
                                  "pass the real file, or another --results name")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._drop_partial_tail()

    def _drop_partial_tail(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0))
        except FileNotFoundError:
            return
        with os.fdopen(fd, "rb+") as stream:
            data = stream.read()
            if data and not data.endswith(b"\n"):
                # a write interrupted by a kill: drop it so the next append starts a fresh line
                stream.truncate(data.rfind(b"\n") + 1)

    def records(self) -> list[dict[str, Any]]:
        return read_records(self.path)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.records())

    def done_keys(self, *, include_errors: bool = True) -> set[str]:
        """Keys of the episodes already recorded (errors count unless ``include_errors=False``).

        An episode counts by its latest record: an error retried successfully is done.
        """
        return {r["key"] for r in self.records() if include_errors or r.get("error") is None}

    def append(self, record: dict[str, Any]) -> None:
        missing = [f for f in REQUIRED_FIELDS if f not in record]
        if missing:
            raise KeyError(f"episode record lacks fields {missing}: {record}")
        line = (json.dumps(record, sort_keys=True, default=str) + "\n").encode()
        # O_APPEND | O_NOFOLLOW, and one os.write per line: a kill leaves at most a partial last line
        with open_append(self.path) as stream:
            fd = stream.fileno()
            written = os.write(fd, line)
            if written != len(line):
                raise OSError(f"short write to {self.path} ({written}/{len(line)} bytes)")
            os.fsync(fd)
