"""Issue 21 item 3: one evaluation at a time on a results file (two processes).

Before, two evaluations with different setups on one results file both ran and mixed
their records. Now the second is refused with the holder's pid; a lock left by a killed
evaluation is taken over; worker processes need no lock of their own.
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate, merge_shards, read_records
from nowwam.eval.__main__ import main
from nowwam.folder_lock import FolderBusyError, FolderLock, lock_path_beside

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from fake_env import fake_env_fn  # noqa: E402

ROOT = HERE.parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{HERE}", "OMP_NUM_THREADS": "1"}

# a slow evaluation (0.2 s per step, 3 episodes of 20 steps) in another process
SLOW = """
import sys
from fake_env import fake_env_fn
from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate
tasks = [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options={"sleep": 0.2, "max_episode_steps": 20})
         for i in range(3)]
evaluate(tasks, sys.argv[1], policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False,
         env_options={"image_size": 8})
"""


def _tasks(**options):
    return [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options={"max_episode_steps": 4, **options}) for i in range(3)]


def _wait_for_holder(results, pid, timeout=120.0):
    lock = FolderLock(lock_path_beside(results))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        holder = lock.holder()
        if holder and holder.get("pid") == pid:
            return
        time.sleep(0.1)
    raise AssertionError(f"pid {pid} never took the lock of {results}")


def test_a_second_evaluation_is_refused_by_name_and_a_dead_ones_lock_taken_over(tmp_path, capsys):
    results = tmp_path / "r.jsonl"
    slow = subprocess.Popen([sys.executable, "-c", SLOW, str(results)], env=ENV, cwd=tmp_path)
    try:
        _wait_for_holder(results, slow.pid)
        # another setup (no image) on the same file: refused before anything is written
        before = read_records(results, latest=False)
        with pytest.raises(FolderBusyError, match=rf"results file .*r\.jsonl is in use by pid {slow.pid}"):
            evaluate(_tasks(), results, policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False)
        assert all(r["setup"]["env_options"] == {"image_size": 8} for r in read_records(results, latest=False))
        assert len(read_records(results, latest=False)) <= len(before) + 3
        code = main(["--results", str(results), "--suites", "libero_goal", "--task-ids", "0", "--episodes", "1",
                     "--env-fn", "fake_env:cli_env_fn", "--max-steps", "12", "--no-progress"])
        assert code == 2 and f"pid {slow.pid}" in capsys.readouterr().err
    finally:
        slow.send_signal(signal.SIGKILL)
        slow.wait()
    # the killed evaluation's lock is stale: the next run takes it over and resumes its episodes
    records = evaluate(_tasks(sleep=0.0), results, policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False,
                       env_options={"image_size": 8})
    assert len(records) == 3 and FolderLock(lock_path_beside(results)).holder()["pid"] == os.getpid()


def test_workers_run_under_the_parents_lock(tmp_path):
    # the workers never take the lock (they write nothing): a run with workers completes
    results = tmp_path / "r.jsonl"
    records = evaluate(_tasks(succeed_at=2), results, policy_fn=ConstantChunkPolicy, env_fn=fake_env_fn,
                       num_workers=2, progress=False)
    assert [r["success"] for r in records] == [True] * 3
    with FolderLock(lock_path_beside(results)):  # released at the end of the run
        pass


def test_merge_refuses_while_a_shard_is_running(tmp_path):
    results = tmp_path / "r.jsonl"
    for k in (1, 2):
        evaluate(_tasks(), results, policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False, shard=(k, 2))
    from nowwam.eval.shard import shard_results_path

    shard = shard_results_path(results, 2, 2)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom nowwam.folder_lock import FolderLock, "
                               "lock_path_beside\nFolderLock(lock_path_beside(sys.argv[1])).acquire()\ntime.sleep(120)",
                               str(shard)], env=ENV)
    try:
        _wait_for_holder(shard, holder.pid)
        with pytest.raises(FolderBusyError, match=f"pid {holder.pid}"):
            merge_shards(results)
        assert not results.exists()
    finally:
        holder.kill()
        holder.wait()
    assert len(merge_shards(results)) == 3
