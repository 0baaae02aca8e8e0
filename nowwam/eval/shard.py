"""Sharded evaluation: split a protocol over machines, then merge and check it.

Every shard runs the same command with ``--shard K/N`` (K = 1..N). Shard K takes
the K-th of N contiguous, near-equal blocks of the task list (contiguous, so
episodes of one task stay together and share an env), writes its records to
``<results stem>.shard-K-of-N.jsonl`` and a manifest listing its episode keys
and a digest of the whole protocol. :func:`merge_shards` checks that all N
shards are there, that they split the same protocol, that every episode of it
was recorded exactly once (by exactly one shard), with one setup, one policy
(a digest of its weights, :mod:`nowwam.eval.identity`) and one run id, and
then writes the merged records to ``results`` -- the file an unsharded run
would have written.

A merge or a shard killed half-way through a write leaves a hidden
``.<name>.<random>.tmp`` beside the file it was writing (never half a file).
The merge holds the locks of the merged file and of every shard, so no writer
of those names is alive: it removes their leftovers and logs a warning naming
them.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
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


log = logging.getLogger(__name__)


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


_PROTOCOL_FIELDS = ("shard", "num_shards", "protocol_size", "protocol_digest", "keys")


def write_shard_manifest(results: str | os.PathLike, protocol_keys: Sequence[str], shard: int, num_shards: int, *,
                         policy_digest: str | None = None, run_id: str | None = None) -> Path:
    """Write (or check, when resuming) the manifest of one shard; returns its path.

    The manifest names the shard's episodes, the whole protocol (a digest of its
    keys), the weights of the policy (``policy_digest``) and the evaluation's
    ``run_id`` (:mod:`nowwam.eval.identity`). Resuming a shard with another
    policy or setup updates the last two: the records' own setups decide
    whether that is allowed (:class:`~nowwam.eval.setup.SetupMismatchError`).

    Raises:
        IncompleteEvaluationError: the shard's folder already holds a manifest
            for another protocol or split (a changed task list).
    """
    path = shard_manifest_path(results, shard, num_shards)
    keys = shard_tasks(list(protocol_keys), shard, num_shards)
    manifest = {"shard": shard, "num_shards": num_shards, "protocol_size": len(protocol_keys),
                "protocol_digest": protocol_digest(list(protocol_keys)), "keys": keys,
                "policy_digest": policy_digest, "run_id": run_id}
    if path.exists():
        old = _read_manifest(path)
        if any(old.get(f) != manifest[f] for f in _PROTOCOL_FIELDS):
            raise IncompleteEvaluationError(
                f"{path} was written for another task list ({old.get('protocol_size')} episodes, digest "
                f"{str(old.get('protocol_digest'))[:12]}; now {len(protocol_keys)}, {manifest['protocol_digest'][:12]}); "
                "run every shard with the same protocol arguments, or use another --results name"
            )
        if old == manifest:
            return path
    atomic_write(path, json.dumps(manifest) + "\n")
    return path


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise IncompleteEvaluationError(f"shard manifest {path} is not valid JSON ({err}); rerun that shard") from err
    if not isinstance(manifest, dict):
        raise IncompleteEvaluationError(f"shard manifest {path} is not a JSON object; rerun that shard")
    missing = [f for f in _PROTOCOL_FIELDS if f not in manifest]
    if missing:
        raise IncompleteEvaluationError(f"shard manifest {path} lacks {', '.join(repr(f) for f in missing)}; "
                                        "rerun that shard")
    if not isinstance(manifest["keys"], list) or not all(isinstance(k, str) for k in manifest["keys"]):
        raise IncompleteEvaluationError(f"shard manifest {path}: 'keys' is not a list of episode keys; "
                                        "rerun that shard")
    return manifest


def _find_manifests(results: Path) -> dict[tuple[int, int], Path]:
    # a listing and a regex, not a glob: a results name may hold glob characters ("r[1].jsonl")
    pattern = re.compile(re.escape(results.stem) + r"\.shard-(\d+)-of-(\d+)\.manifest\.json")
    try:
        names = os.listdir(results.parent)
    except FileNotFoundError:
        names = []
    found = {}
    for name in sorted(names):
        match = pattern.fullmatch(name)
        if match:
            found[(int(match.group(1)), int(match.group(2)))] = results.parent / name
    return found


def _clean_stale_temps(targets: Sequence[Path]) -> list[Path]:
    """Remove the ``.<name>.<8 chars>.tmp`` leftovers of killed writes of ``targets`` (their locks are held)."""
    stale = []
    for folder in sorted({t.parent for t in targets}):
        names = [t.name for t in targets if t.parent == folder]
        # a listing and a regex, not a glob (glob characters in a name); the random part of
        # atomic_write's (and the older mkstemp's) temp names is 8 characters
        pattern = re.compile(r"\.(?:" + "|".join(re.escape(n) for n in names) + r")\.[A-Za-z0-9_]{8}\.tmp")
        try:
            entries = sorted(os.listdir(folder))
        except FileNotFoundError:
            continue
        for entry in entries:
            path = folder / entry
            if pattern.fullmatch(entry) and (path.is_symlink() or path.is_file()):  # a link itself, never its target
                path.unlink(missing_ok=True)
                stale.append(path)
    if stale:
        log.warning("removed %d temporary file(s) left by a killed merge or shard in %s: %s", len(stale),
                    stale[0].parent, ", ".join(p.name for p in stale))
    return stale


def _check_identity(manifests: dict[int, dict[str, Any]], paths: dict[int, Path]) -> list[str]:
    """Problems with the shards' policies and run ids (one policy, one run), as messages naming the manifests."""
    old = [k for k, m in manifests.items() if "policy_digest" not in m]
    if old and len(old) < len(manifests):
        return [f"shard(s) {old} carry no policy digest (written by an older nowwam) while the others do, so they "
                f"cannot be shown to have run the same weights; rerun them ({', '.join(str(paths[k]) for k in old)})"]
    if old:
        log.warning("the shards of %s carry no policy digest (written by an older nowwam): merged without checking "
                    "that they ran one policy", paths[1].parent)
        return []
    problems = []
    for field, what in (("policy_digest", "different policies (weights digests)"),
                        ("run_id", "different runs (run ids)")):
        values = {k: m.get(field) for k, m in manifests.items()}
        if len(set(values.values())) > 1:
            shown = ", ".join(f"{str(v)[:12]} in shard {k} ({paths[k]})" for k, v in values.items())
            problems.append(f"the shards ran {what}: {shown}")
            break  # other weights give other run ids: one message is enough
    return problems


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
            protocol, setup, policy or run, an episode missing, recorded twice
            or foreign, an unreadable manifest or record (each names its file).
        FolderBusyError: a shard is still running, or another merge is (the holder is named).
    """
    results = Path(results)
    found = _find_manifests(results)
    if not found:
        raise IncompleteEvaluationError(f"no shard manifests {results.stem}.shard-K-of-N.manifest.json in {results.parent}")
    counts = sorted({n for _, n in found})
    if len(counts) != 1:
        raise IncompleteEvaluationError(f"shards of different splits in {results.parent}: N = {counts}; remove the stale ones")
    num = counts[0]
    absent = [k for k in range(1, num + 1) if (k, num) not in found]
    if absent:
        raise IncompleteEvaluationError(f"shards {absent} of {num} have not started (no manifest); run them first")
    paths = {k: found[(k, num)] for k in range(1, num + 1)}
    manifests = {k: _read_manifest(path) for k, path in paths.items()}
    digests = {k: m["protocol_digest"] for k, m in manifests.items()}
    if len(set(digests.values())) != 1:
        shown = ", ".join(f"{str(d)[:12]} ({paths[k]})" for k, d in digests.items())
        raise IncompleteEvaluationError(f"the shards were run on different task lists (protocol digests {shown}); "
                                        "rerun them with the same protocol arguments")
    protocol = [key for m in manifests.values() for key in m["keys"]]
    if protocol_digest(protocol) != manifests[1]["protocol_digest"] or len(protocol) != manifests[1]["protocol_size"]:
        raise IncompleteEvaluationError(f"the shard manifests {', '.join(map(str, paths.values()))} do not add up to "
                                        "their protocol (edited or mixed files)")
    # the merged file and every shard's file are locked: no shard may still be running, no second merge
    with contextlib.ExitStack() as locks:
        for path in [results] + [shard_results_path(results, k, num) for k in range(1, num + 1)]:
            locks.enter_context(FolderLock(lock_path_beside(path), f"results file {path}").acquire(wait=False))
        # nobody writes these names now: a temp file of one is what a killed merge or shard left
        _clean_stale_temps([results] + list(paths.values()))
        by_key, problems = _collect(results, num, manifests)
        problems += _check_identity(manifests, paths)
        missing = [key for key in protocol if key not in by_key]
        if missing:
            problems.insert(0, f"{len(missing)} episode(s) not recorded, e.g. {missing[:3]}")
        if problems:
            shown = "\n  ".join(problems[:20]) + ("\n  ..." if len(problems) > 20 else "")
            raise IncompleteEvaluationError(f"cannot merge {num} shard(s) of {results}:\n  {shown}")
        if results.exists() and not overwrite:
            raise IncompleteEvaluationError(f"{results} exists; pass overwrite=True (--overwrite) to replace it "
                                            "with the merge")
        merged = [by_key[key] for key in protocol]
        atomic_write(results, "".join(json.dumps(r, sort_keys=True, default=str) + "\n" for r in merged))
        return merged


def _collect(results: Path, num: int, manifests: dict[int, dict[str, Any]]) -> tuple[dict[str, dict], list[str]]:
    """The shards' records by key, and what is wrong with them (twice, foreign, another setup or run)."""
    owner: dict[str, int] = {}
    by_key: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    setups: dict[str, tuple[int, Any]] = {}
    for shard, manifest in manifests.items():
        expected = set(manifest["keys"])
        path = shard_results_path(results, shard, num)
        try:
            records = read_records(path)
        except ValueError as err:  # names the file and the line
            raise IncompleteEvaluationError(str(err)) from err
        other_run = []
        for record in records:
            key = record.get("key") if isinstance(record, dict) else None
            if not isinstance(key, str):
                raise IncompleteEvaluationError(f"{path}: a record with no 'key' ({str(record)[:80]}); "
                                                "fix or rerun that shard")
            if key in owner and owner[key] != shard:
                problems.append(f"{key}: recorded by shards {owner[key]} and {shard}")
                continue
            if key not in expected:
                problems.append(f"{key}: recorded by shard {shard} but not part of it")
                continue
            owner[key], by_key[key] = shard, record
            setups.setdefault(json.dumps(record.get("setup"), sort_keys=True), (shard, record.get("setup")))
            if record.get("run_id") != manifest.get("run_id"):
                other_run.append(key)
        if other_run:
            problems.append(f"{len(other_run)} record(s) of {path} belong to another run than its manifest "
                            f"(run id {manifest.get('run_id')}), e.g. {other_run[:2]}; rerun them with --rerun-changed")
    if len(setups) > 1:
        (s1, a), (s2, b) = list(setups.values())[:2]
        problems.append(f"shards ran with different setups (shard {s1} vs {s2}: {'; '.join(setup_changes(a, b))})")
    return by_key, problems
