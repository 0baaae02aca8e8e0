"""Harness behaviour on a fake env: chunking, error isolation, worker death, resume after SIGKILL."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate, read_records
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import fake_env_fn  # noqa: E402

HERE = Path(__file__).parent


class CountingPolicy(TensorDictModuleBase):
    """Emits chunks whose first action dim is the chunk's step index; counts calls."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = [STATE_KEY], [ACTION_CHUNK_KEY]
        self.calls = []

    def forward(self, td):
        state = td.get(STATE_KEY)
        self.calls.append(state[..., 0].flatten()[0].item())
        chunk = torch.zeros(*state.shape[:-1], 16, 7)
        chunk[..., 0] = torch.arange(16.0) / 16
        td.set(ACTION_CHUNK_KEY, chunk)
        return td


def _tasks(*options):
    return [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options=o) for i, o in enumerate(options)]


def test_chunk_execution_replans_every_12_steps(tmp_path):
    policy = CountingPolicy()
    records = evaluate(_tasks({"max_episode_steps": 30}), tmp_path / "r.jsonl", policy=policy, env_fn=fake_env_fn)
    assert records[0]["steps"] == 30 and records[0]["error"] is None and not records[0]["success"]
    # queried at env steps 0, 12, 24 (the state carries the step count)
    assert policy.calls == [0.0, 12.0, 24.0]


def test_errors_are_isolated_and_recorded(tmp_path):
    tasks = _tasks({"succeed_at": 3}, {"raise_at": 2}, {"succeed_at": 5})
    records = evaluate(tasks, tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env_fn)
    assert [r["success"] for r in records] == [True, False, True]
    assert [r["steps"] for r in records] == [3, 0, 5]
    assert records[1]["error"].startswith("RuntimeError: simulated simulator failure")
    assert records[0]["instruction"] == "do it"


def test_worker_death_is_recorded_and_run_continues(tmp_path):
    tasks = _tasks({"succeed_at": 2}, {"die_at": 1}, {"succeed_at": 2}, {"succeed_at": 4})
    records = evaluate(tasks, tmp_path / "r.jsonl", policy_fn=ConstantChunkPolicy, env_fn=fake_env_fn, num_workers=2)
    assert len(records) == 4
    assert "worker process died" in records[1]["error"]
    assert [r["success"] for r in records] == [True, False, True, True]


def test_episode_timeout_kills_worker(tmp_path):
    tasks = _tasks({"sleep": 5.0, "succeed_at": 3}, {"succeed_at": 1})
    records = evaluate(tasks, tmp_path / "r.jsonl", policy_fn=ConstantChunkPolicy, env_fn=fake_env_fn,
                       num_workers=1, episode_timeout=3.0)
    assert "episode_timeout" in records[0]["error"] and records[1]["success"]


DRIVER = """
import sys
sys.path.insert(0, {here!r})
from fake_env import fake_env_fn
from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate
tasks = [EvalTask("libero_goal", i, name=f"t{{i}}", seed=i, options={{"succeed_at": 4, "sleep": 0.15}}) for i in range(8)]
evaluate(tasks, {path!r}, policy=ConstantChunkPolicy(), env_fn=fake_env_fn)
print("finished")
"""


def test_resume_after_sigkill(tmp_path):
    path = tmp_path / "r.jsonl"
    script = DRIVER.format(here=str(HERE), path=str(path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and len(read_records(path)) < 3:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    first = read_records(path)
    assert 3 <= len(first) < 8, "the run must be killed mid-way"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0 and "finished" in out.stdout, out.stderr[-2000:]
    final = read_records(path)
    keys = [r["key"] for r in final]
    assert len(keys) == len(set(keys)) == 8
    # the episodes finished before the kill were not redone
    assert final[: len(first)] == first
    assert all(r["success"] for r in final)
