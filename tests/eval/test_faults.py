"""Fault injection for evaluation (fake env, no simulator): each fault is reported, none corrupts the results.

Faults: a read-only video folder, a worker that cannot start, bad command-line values,
a crashing env, a changed setup on resume.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nowwam.eval import ConstantChunkPolicy, EvalTask, SetupMismatchError, WorkerStartupError, evaluate, read_records
from nowwam.eval.__main__ import main

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from fake_env import (failing_policy_factory, fake_env_fn, folder_policy_64px_factory,  # noqa: E402
                      folder_policy_no_gripper_factory)

ROOT = HERE.parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{HERE}", "OMP_NUM_THREADS": "1"}


def _tasks(*options):
    return [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options=o) for i, o in enumerate(options)]


def test_full_disk_during_video_write_keeps_the_outcome(tmp_path, monkeypatch):
    import errno

    import nowwam.eval.video

    def full_disk(frames, path, fps=10):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(nowwam.eval.video, "save_video", full_disk)
    with pytest.warns(RuntimeWarning, match="No space left"):
        records = evaluate(_tasks({"succeed_at": 2, "image_size": 8}), tmp_path / "r.jsonl", policy=ConstantChunkPolicy(),
                           env_fn=fake_env_fn, video_dir=tmp_path / "videos")
    assert records[0]["success"] and records[0]["error"] is None and "No space left" in records[0]["video_error"]
    assert read_records(tmp_path / "r.jsonl") == records


def test_unwritable_video_folder_is_a_warning_not_an_error(tmp_path):
    # a regular file where the folder should be: no video can be written there (for root too)
    videos = tmp_path / "videos"
    videos.write_text("not a folder")
    with pytest.warns(RuntimeWarning, match="video not written"):
        records = evaluate(_tasks({"succeed_at": 2, "image_size": 8}, {"image_size": 8}), tmp_path / "r.jsonl",
                           policy=ConstantChunkPolicy(), env_fn=fake_env_fn, video_dir=videos)
    assert [r["success"] for r in records] == [True, False]
    assert all(r["error"] is None and r["video_error"] and "video" not in r for r in records)
    assert all("videos" in r["video_error"] for r in records)  # the folder is named, not a missing frame key
    # with a writable folder the same episodes get their videos
    ok = evaluate(_tasks({"succeed_at": 2, "image_size": 8}), tmp_path / "r2.jsonl", policy=ConstantChunkPolicy(),
                  env_fn=fake_env_fn, video_dir=tmp_path / "videos_ok")
    assert Path(ok[0]["video"]).exists() and "video_error" not in ok[0]


def test_worker_startup_failure_stops_early_with_the_cause(tmp_path):
    tasks = _tasks(*[{"succeed_at": 1}] * 6)
    with pytest.raises(WorkerStartupError, match="simulated missing checkpoint"):
        evaluate(tasks, tmp_path / "r.jsonl", policy_fn=failing_policy_factory, env_fn=fake_env_fn, num_workers=1)
    # nothing was burnt: no episode recorded as "worker died", a fixed rerun runs them all
    assert read_records(tmp_path / "r.jsonl") == []


@pytest.mark.parametrize("factory, env_options, message", [
    (folder_policy_64px_factory, {"image_size": 224}, "the policy reads 64-px images but the libero envs are built at 224"),
    (folder_policy_no_gripper_factory, {"image_size": 64}, "records no gripper convention"),
])
def test_workers_refuse_the_policies_an_in_process_run_refuses(tmp_path, factory, env_options, message):
    """The checks run in each worker on the policy it built: the same ValueError, before any episode."""
    tasks = _tasks(*[{"succeed_at": 1}] * 3)
    for workers in (0, 2):
        with pytest.raises(ValueError, match=message):
            evaluate(tasks, tmp_path / f"r{workers}.jsonl", policy_fn=factory, env_fn=fake_env_fn,
                     env_options=env_options, num_workers=workers, progress=False)
        assert read_records(tmp_path / f"r{workers}.jsonl") == []
    # the same folder on envs of its own size runs on the workers
    ok = evaluate(tasks, tmp_path / "ok.jsonl", policy_fn=folder_policy_64px_factory, env_fn=fake_env_fn,
                  env_options={"image_size": 64}, num_workers=2, progress=False)
    assert [r["error"] for r in ok] == [None] * 3


def test_worker_that_dies_before_ready_is_a_startup_failure(tmp_path):
    # a factory the spawned child cannot unpickle (defined in __main__ of no module) dies before "ready"
    script = f"""
import sys
sys.path.insert(0, {str(HERE)!r})
from fake_env import fake_env_fn
from nowwam.eval import EvalTask, WorkerStartupError, evaluate
def factory():
    raise AssertionError("never called")
tasks = [EvalTask("libero_goal", i, name=f"t{{i}}", options={{"succeed_at": 1}}) for i in range(4)]
try:
    evaluate(tasks, {str(tmp_path / 'r.jsonl')!r}, policy_fn=factory, env_fn=fake_env_fn, num_workers=1)
except WorkerStartupError as err:
    print("STARTUP", err)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=ENV, timeout=300)
    assert "STARTUP" in out.stdout and "before it was ready" in out.stdout, out.stdout + out.stderr[-2000:]
    assert read_records(tmp_path / "r.jsonl") == []


@pytest.mark.parametrize("flags, message", [
    (["--suites", "libero_gaol"], "unknown libero suite"),
    (["--suites", "libero_goal", "--task-ids", "10"], "out of range for libero_goal"),
    (["--max-steps", "abc"], "--max-steps"),
    (["--max-steps", "0"], "--max-steps"),
    (["--image-size", "0"], "--image-size"),
    (["--workers", "-1"], "--workers"),
    (["--episodes", "-1"], "--episodes"),
    (["--episodes", "51"], "--episodes"),
    (["--chunk-size", "8", "--execute", "12"], "--execute"),
    (["--shard", "3/2"], "--shard"),
    (["--benchmark", "liberoplus", "--categories", "weather"], "--categories"),
    (["--episode-timeout", "0"], "--episode-timeout"),
])
def test_bad_cli_values_are_refused_before_anything_runs(tmp_path, capsys, flags, message):
    results = tmp_path / "r.jsonl"
    with pytest.raises(SystemExit) as info:
        main(["--results", str(results), "--env-fn", "fake_env:cli_env_fn", *flags])
    assert info.value.code == 2
    assert message in capsys.readouterr().err
    assert not results.exists()


def test_crashing_env_exits_non_zero_and_the_table_shows_errors_apart(tmp_path, capsys):
    results = tmp_path / "r.jsonl"
    code = main(["--results", str(results), "--suites", "libero_goal", "--task-ids", "0", "--episodes", "2",
                 "--env-fn", "fake_env:crashing_env_fn", "--no-progress"])
    assert code == 1
    records = read_records(results)
    assert len(records) == 2 and all(r["error"].startswith("RuntimeError: simulated env build failure") for r in records)
    table = json.loads((tmp_path / "success_table.json").read_text())
    assert table["All"]["Overall"] == {"n": 0, "success": 0, "errors": 2, "sr": None}
    assert "2 of 2 episode(s) errored" in capsys.readouterr().err


def test_changed_env_option_on_resume_refuses_or_reruns(tmp_path, capsys):
    results = tmp_path / "r.jsonl"
    base = ["--results", str(results), "--suites", "libero_goal", "--task-ids", "0", "1", "--episodes", "2",
            "--env-fn", "fake_env:cli_env_fn", "--no-progress"]
    assert main([*base, "--max-steps", "20"]) == 0
    first = read_records(results)
    assert len(first) == 4 and all(r["setup"]["env_options"]["max_steps"] == 20 for r in first)
    capsys.readouterr()
    # after fixing a flag, a re-run must not skip everything and reprint the old table
    assert main([*base, "--max-steps", "25"]) == 2
    err = capsys.readouterr().err
    assert "env_options.max_steps: 20 -> 25" in err and "--rerun-changed" in err
    assert read_records(results) == first
    assert main([*base, "--max-steps", "25", "--rerun-changed"]) == 0
    rerun = read_records(results)
    assert [r["key"] for r in rerun] == [r["key"] for r in first]
    assert all(r["setup"]["env_options"]["max_steps"] == 25 for r in rerun)
    failed = [r for r in rerun if not r["success"]]
    assert failed and all(r["steps"] == 25 for r in failed)
    # the same settings again: everything is done, nothing re-runs
    assert main([*base, "--max-steps", "25"]) == 0 and read_records(results) == rerun


def test_changed_setup_refuses_in_the_api(tmp_path):
    tasks = _tasks({"succeed_at": 2})
    evaluate(tasks, tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env_fn, env_options={})
    with pytest.raises(SetupMismatchError, match="chunk_size: 16 -> 8"):
        evaluate(tasks, tmp_path / "r.jsonl", policy=ConstantChunkPolicy(chunk_size=8), env_fn=fake_env_fn,
                 chunk_size=8, execute=4)
