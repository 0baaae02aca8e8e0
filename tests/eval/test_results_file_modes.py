"""A results folder is readable by a colleague: records, shard manifests, the merge, tables and locks
get the mode open() gives under the umask (issue "policies and runs as users keep and share them", item 4)."""
import os
import sys
from pathlib import Path

from nowwam.eval import ConstantChunkPolicy, evaluate, libero_tasks, merge_shards, save_table

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import cli_env_fn  # noqa: E402


def test_every_file_of_a_merged_results_folder_gets_the_mode_open_gives(tmp_path):
    results = tmp_path / "results" / "r.jsonl"
    kwargs = dict(policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 12}, progress=False)
    tasks = libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=1)
    old = os.umask(0o002)
    try:
        for k in (1, 2):
            evaluate(tasks, results, shard=(k, 2), **kwargs)
        save_table(merge_shards(results), results.parent)
    finally:
        os.umask(old)
    modes = {p.name: os.stat(p).st_mode & 0o777 for p in results.parent.iterdir()}
    assert {"r.jsonl", "r.shard-1-of-2.jsonl", "r.shard-1-of-2.manifest.json", "success_table.md",
            ".r.jsonl.lock"} <= set(modes), sorted(modes)
    assert set(modes.values()) == {0o664}, modes
