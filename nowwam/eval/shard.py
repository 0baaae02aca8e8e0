"""Sharded evaluation: split a protocol over machines, then merge and check it.

Every shard runs the same command with ``--shard K/N`` (K = 1..N). Shard K takes
the K-th of N contiguous, near-equal blocks of the task list (contiguous, so
episodes of one task stay together and share an env), writes its records to
``<results stem>.shard-K-of-N.jsonl`` and a manifest listing its episode keys
and a digest of the whole protocol. :func:`merge_shards` checks that all N
shards are there, that they split the same protocol, that every episode of it
was recorded exactly once (by exactly one shard), and with one setup, and then
writes the merged records to ``results`` -- the file an unsharded run would
have written.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nowwam.eval.records import read_records
from nowwam.eval.setup import setup_changes
from nowwam.folder_lock import FolderLock, lock_path_beside
from nowwam.safe_write import atomic_write

__all__ = [
    "IncompleteEvaluationError",
    "merge_shards",
    "parse_shard",
    "protocol_digest",
    "shard_manifest_path",
    "shard_results_path",
    "shard_tasks",
    "write_shard_manifest",
]


class IncompleteEvaluationError(RuntimeError):
    """Shards are missing, disagree, or do not cover the protocol exactly once."""


def parse_shard(text: str | Sequence[int]) -> tuple[int, int]:
    """``"K/N"`` -> ``(K, N)`` with ``1 <= K <= N``.

    Examples:
        >>> parse_shard("2/4")
        (2, 4)
        >>> parse_shard("0/4")
        Traceback (most recent call last):
        ValueError: --shard must be K/N with 1 <= K <= N (e.g. 1/4 .. 4/4), got '0/4'
    """
    if not isinstance(text, str):
        shard, num = (int(x) for x in text)
    else:
        match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        shard, num = (int(match.group(1)), int(match.group(2))) if match else (0, 0)
    if not 1 <= shard <= num:
        raise ValueError(f"--shard must be K/N with 1 <= K <= N (e.g. 1/4 .. 4/4), got {text!r}")
    return shard, num


def shard_tasks(tasks: Sequence[Any], shard: int, num_shards: int) -> list[Any]:
    """Block ``shard`` (1-based) of ``num_shards`` near-equal contiguous blocks of ``tasks``.

    Examples:
        >>> [shard_tasks(list(range(7)), k, 3) for k in (1, 2, 3)]
        [[0, 1, 2], [3, 4], [5, 6]]
    """
    shard, num_shards = parse_shard((shard, num_shards))
    size, extra = divmod(len(tasks), num_shards)
    start = (shard - 1) * size + min(shard - 1, extra)
    return list(tasks[start : start + size + (1 if shard <= extra else 0)])


def protocol_digest(keys: Sequence[str]) -> str:
    """Digest of an ordered list of episode keys."""
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


def shard_results_path(results: str | os.PathLike, shard: int, num_shards: int) -> Path:
    """``out/r.jsonl`` -> ``out/r.shard-2-of-4.jsonl``."""
    results = Path(results)
    return results.with_name(f"{results.stem}.shard-{shard}-of-{num_shards}{results.suffix or '.jsonl'}")


def shard_manifest_path(results: str | os.PathLike, shard: int, num_shards: int) -> Path:
    return shard_results_path(results, shard, num_shards).with_suffix(".manifest.json")


def write_shard_manifest(results: str | os.PathLike, protocol_keys: Sequence[str], shard: int, num_shards: int) -> Path:
    """Write (or check, when resuming) the manifest of one shard; returns its path.

    Raises:
        IncompleteEvaluationError: the shard's folder already holds a manifest
            for another protocol or split (a changed task list).
    """
    path = shard_manifest_path(results, shard, num_shards)
    keys = shard_tasks(list(protocol_keys), shard, num_shards)
    manifest = {"shard": shard, "num_shards": num_shards, "protocol_size": len(protocol_keys),
                "protocol_digest": protocol_digest(list(protocol_keys)), "keys": keys}
    if path.exists():
        old = json.loads(path.read_text())
        if old != manifest:
            raise IncompleteEvaluationError(
                f"{path} was written for another task list ({old.get('protocol_size')} episodes, digest "
                f"{str(old.get('protocol_digest'))[:12]}; now {len(protocol_keys)}, {manifest['protocol_digest'][:12]}); "
                "run every shard with the same protocol arguments, or use another --results name"
            )
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(manifest) + "\n")
    return path


def merge_shards(results: str | os.PathLike, *, overwrite: bool = False) -> list[dict[str, Any]]:
    """Check the shards of ``results`` and merge them into ``results``.

    Args:
        results: the ``--results`` path the shards were run with.
        overwrite: replace an existing ``results`` file.

    Returns:
        The merged records, in protocol order (errored episodes included; they
        count as present).

    Raises:
        IncompleteEvaluationError: no shard, a missing shard, shards of another
            protocol or setup, an episode missing, recorded twice or foreign.
    """
    results = Path(results)
    pattern = re.compile(re.escape(results.stem) + r"\.shard-(\d+)-of-(\d+)\.manifest\.json$")
    found = {}
    for path in sorted(results.parent.glob(f"{results.stem}.shard-*-of-*.manifest.json")):
        match = pattern.match(path.name)
        if match:
            found[(int(match.group(1)), int(match.group(2)))] = path
    if not found:
        raise IncompleteEvaluationError(f"no shard manifests {results.stem}.shard-K-of-N.manifest.json in {results.parent}")
    counts = sorted({n for _, n in found})
    if len(counts) != 1:
        raise IncompleteEvaluationError(f"shards of different splits in {results.parent}: N = {counts}; remove the stale ones")
    num = counts[0]
    absent = [k for k in range(1, num + 1) if (k, num) not in found]
    if absent:
        raise IncompleteEvaluationError(f"shards {absent} of {num} have not started (no manifest); run them first")
    manifests = [json.loads(found[(k, num)].read_text()) for k in range(1, num + 1)]
    digests = {m["protocol_digest"] for m in manifests}
    if len(digests) != 1:
        raise IncompleteEvaluationError("the shards were run on different task lists (protocol digests differ); "
                                        "rerun them with the same protocol arguments")
    protocol = [key for m in manifests for key in m["keys"]]
    if protocol_digest(protocol) != manifests[0]["protocol_digest"] or len(protocol) != manifests[0]["protocol_size"]:
        raise IncompleteEvaluationError("the shard manifests do not add up to their protocol (edited or mixed files)")
    # the merged file and every shard's file are locked: no shard may still be running, no second merge
    with contextlib.ExitStack() as locks:
        for path in [results] + [shard_results_path(results, k, num) for k in range(1, num + 1)]:
            locks.enter_context(FolderLock(lock_path_beside(path), f"results file {path}").acquire(wait=False))
        owner: dict[str, int] = {}
        by_key: dict[str, dict[str, Any]] = {}
        problems: list[str] = []
        setups: dict[str, tuple[int, Any]] = {}
        for shard, manifest in enumerate(manifests, 1):
            expected = set(manifest["keys"])
            for record in read_records(shard_results_path(results, shard, num)):
                key = record["key"]
                if key in owner and owner[key] != shard:
                    problems.append(f"{key}: recorded by shards {owner[key]} and {shard}")
                    continue
                if key not in expected:
                    problems.append(f"{key}: recorded by shard {shard} but not part of it")
                    continue
                owner[key], by_key[key] = shard, record
                setups.setdefault(json.dumps(record.get("setup"), sort_keys=True), (shard, record.get("setup")))
        missing = [key for key in protocol if key not in by_key]
        if missing:
            problems.append(f"{len(missing)} episode(s) not recorded, e.g. {missing[:3]}")
        if len(setups) > 1:
            (s1, a), (s2, b) = list(setups.values())[:2]
            problems.append(f"shards ran with different setups (shard {s1} vs {s2}: {'; '.join(setup_changes(a, b))})")
        if problems:
            shown = "\n  ".join(problems[:20]) + ("\n  ..." if len(problems) > 20 else "")
            raise IncompleteEvaluationError(f"cannot merge {num} shard(s) of {results}:\n  {shown}")
        if results.exists() and not overwrite:
            raise IncompleteEvaluationError(f"{results} exists; pass overwrite=True (--overwrite) to replace it with the merge")
        merged = [by_key[key] for key in protocol]
        atomic_write(results, "".join(json.dumps(r, sort_keys=True, default=str) + "\n" for r in merged))
        return merged
