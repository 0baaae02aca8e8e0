"""Sharded evaluation (issue 13 item 2): shards merged equal one unsharded run; merge checks coverage."""
import json
import sys
from pathlib import Path

import pytest

from nowwam.eval import (
    ConstantChunkPolicy,
    IncompleteEvaluationError,
    evaluate,
    libero_tasks,
    merge_shards,
    read_records,
    shard_tasks,
)
from nowwam.eval.__main__ import main
from nowwam.eval.shard import shard_results_path

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import cli_env_fn  # noqa: E402


def _strip(records):
    return [{k: v for k, v in r.items() if k != "time_s"} for r in records]


def _tasks():
    return libero_tasks(["libero_goal", "libero_object"], task_ids=[0, 1, 2], episodes=3)  # 18 episodes


def test_shards_partition_the_task_list():
    tasks = _tasks()
    parts = [shard_tasks(tasks, k, 4) for k in range(1, 5)]
    assert [len(p) for p in parts] == [5, 5, 4, 4]
    assert [t for p in parts for t in p] == tasks
    assert shard_tasks(tasks, 2, 4) == parts[1]  # deterministic
    with pytest.raises(ValueError, match="1 <= K <= N"):
        shard_tasks(tasks, 0, 4)


def test_two_shards_merged_equal_one_unsharded_run(tmp_path):
    tasks = _tasks()
    kwargs = dict(policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 12}, progress=False)
    whole = evaluate(tasks, tmp_path / "whole" / "r.jsonl", **kwargs)
    sharded = tmp_path / "sharded" / "r.jsonl"
    with pytest.raises(IncompleteEvaluationError, match=r"shards \[2\] of 2 have not started"):
        evaluate(tasks, sharded, shard="1/2", **kwargs)
        merge_shards(sharded)
    second = evaluate(tasks, sharded, shard=(2, 2), **kwargs)
    assert len(second) == 9 and shard_results_path(sharded, 2, 2).exists()
    merged = merge_shards(sharded)
    assert _strip(merged) == _strip(whole)
    assert _strip(read_records(sharded)) == _strip(read_records(tmp_path / "whole" / "r.jsonl"))
    with pytest.raises(IncompleteEvaluationError, match="exists"):
        merge_shards(sharded)
    assert _strip(merge_shards(sharded, overwrite=True)) == _strip(whole)


def test_merge_refuses_missing_duplicate_and_foreign_episodes(tmp_path):
    tasks = _tasks()
    kwargs = dict(policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 12}, progress=False)
    results = tmp_path / "r.jsonl"
    for k in (1, 2, 3):
        evaluate(tasks, results, shard=(k, 3), **kwargs)
    shard2 = shard_results_path(results, 2, 3)
    lines = shard2.read_text().splitlines(keepends=True)
    shard2.write_text("".join(lines[:-1]))  # shard 2 lost an episode (e.g. killed before it finished)
    with pytest.raises(IncompleteEvaluationError, match="1 episode\\(s\\) not recorded"):
        merge_shards(results)
    shard2.write_text("".join(lines))
    with open(shard_results_path(results, 3, 3), "a") as stream:  # shard 3 also holds one of shard 2's
        stream.write(lines[0])
    with pytest.raises(IncompleteEvaluationError, match="recorded by shards 2 and 3|not part of it"):
        merge_shards(results)
    # a shard run with another task list is refused at its start
    with pytest.raises(IncompleteEvaluationError, match="another task list"):
        evaluate(tasks[:-1], results, shard=(1, 3), **kwargs)


def test_cli_shards_and_merge(tmp_path, capsys):
    results = tmp_path / "r.jsonl"
    base = ["--results", str(results), "--suites", "libero_goal", "--task-ids", "0", "1", "--episodes", "3",
            "--env-fn", "fake_env:cli_env_fn", "--max-steps", "12", "--no-progress"]
    assert main(["merge", "--results", str(results)]) == 2
    assert "no shard manifests" in capsys.readouterr().err
    for k in (1, 2):
        assert main([*base, "--shard", f"{k}/2"]) == 0
    assert main(["merge", "--results", str(results)]) == 0
    table = json.loads((tmp_path / "success_table.json").read_text())
    assert table["All"]["Overall"]["n"] == 6
    assert len(read_records(results)) == 6


def test_a_merge_removes_the_temp_files_of_a_killed_merge_with_a_warning(tmp_path, caplog):
    # issue "policies and runs as users keep and share them", item 6: a killed merge (or shard) leaves
    # `.<name>.<random>.tmp` beside the file it was writing; they piled up, unnamed
    kwargs = dict(policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 12}, progress=False)
    results = tmp_path / "r[1].jsonl"  # glob characters in the name
    for k in (1, 2):
        evaluate(libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=1), results, shard=(k, 2), **kwargs)
    stale = [tmp_path / ".r[1].jsonl.k1ll3d_m.tmp", tmp_path / ".r[1].shard-2-of-2.manifest.json.ab12cd34.tmp"]
    for path in stale:
        path.write_text('{"half": ')
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (tmp_path / ".r[1].jsonl.linked00.tmp").symlink_to(victim)  # a link: removed itself, never its target
    kept = [tmp_path / ".other.jsonl.ab12cd34.tmp", tmp_path / "r[1].jsonl.notes.tmp"]  # not the merge's
    for path in kept:
        path.write_text("mine")
    with caplog.at_level("WARNING", logger="nowwam.eval.shard"):
        assert len(merge_shards(results)) == 2
    assert not any(p.exists() for p in stale) and not (tmp_path / ".r[1].jsonl.linked00.tmp").is_symlink()
    assert all(p.read_text() == "mine" for p in kept) and victim.read_text() == "precious\n"
    assert "removed 3 temporary file(s)" in caplog.text and ".r[1].jsonl.k1ll3d_m.tmp" in caplog.text
