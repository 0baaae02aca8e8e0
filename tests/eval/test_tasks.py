"""Episode identity, init-state reuse warning and progress (fake env, no simulator)."""
import sys
from pathlib import Path

import pytest

from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate, libero_tasks, read_records
from nowwam.eval.tasks import reused_training_states

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import cli_env_fn  # noqa: E402


def test_keys_and_seeds_do_not_depend_on_list_position():
    # issue 12 item 11: adding a suite changed every key and re-ran everything with other seeds
    goal = libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=2)
    both = libero_tasks(["libero_spatial", "libero_goal"], task_ids=[0, 1], episodes=2)
    assert {t.key: t.seed for t in goal}.items() <= {t.key: t.seed for t in both}.items()
    assert len({t.seed for t in both}) == len(both)
    # the key names what defines the episode
    task = EvalTask("libero_goal", 3, benchmark="liberoplus", name="x_light_2", category="light", episode=0, seed=5,
                    options={"perturbations": [{"type": "camera", "level": 2}]})
    assert task.key.startswith("liberoplus/libero_goal/x_light_2/light/0/5/") and '"camera"' in task.key


def test_adding_a_suite_reruns_only_the_new_episodes(tmp_path):
    results = tmp_path / "r.jsonl"
    kwargs = dict(policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 6}, progress=False)
    first = evaluate(libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=2), results, **kwargs)
    evaluate(libero_tasks(["libero_spatial", "libero_goal"], task_ids=[0, 1], episodes=2), results, **kwargs)
    lines = read_records(results, latest=False)
    assert len(lines) == 8 and lines[:4] == first  # the 4 old episodes were not redone


def test_retried_error_replaces_its_record(tmp_path):
    from fake_env import FakeLiberoEnv

    results = tmp_path / "r.jsonl"
    tasks = [EvalTask("libero_goal", 0, name="t0")]
    simulator = {"broken": True}  # a flaky simulator, fixed between the two runs

    def env_fn(task, **kwargs):
        return FakeLiberoEnv(raise_at=2 if simulator["broken"] else None, succeed_at=3)

    assert evaluate(tasks, results, policy=ConstantChunkPolicy(), env_fn=env_fn, progress=False)[0]["error"]
    simulator["broken"] = False
    records = evaluate(tasks, results, policy=ConstantChunkPolicy(), env_fn=env_fn, progress=False, retry_errors=True)
    assert records[0]["success"] and records[0]["error"] is None
    assert len(read_records(results, latest=False)) == 2 and read_records(results) == records


def test_evaluation_on_training_init_states_warns():
    tasks = libero_tasks(["libero_object"], task_ids=[0], episodes=10)
    assert reused_training_states(tasks, {"libero_object/0": range(38, 50)}) == {}
    assert reused_training_states(tasks, {"libero_object/0": range(0, 12)}) == {"libero_object/0": list(range(10))}


def test_harness_warns_on_reused_training_state(tmp_path):
    tasks = libero_tasks(["libero_goal"], task_ids=[0], episodes=2)
    with pytest.warns(UserWarning, match="libero_goal/0: \\[1\\]"):
        evaluate(tasks, tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=cli_env_fn,
                 env_options={"max_steps": 4}, progress=False, train_init_states={"libero_goal/0": [1, 45]})


def test_progress_bar_counts_episodes(tmp_path, capsys):
    tasks = libero_tasks(["libero_goal"], task_ids=[0], episodes=3)
    evaluate(tasks, tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 4})
    err = capsys.readouterr().err
    assert "eval" in err and "3/3" in err and "ok=2" in err and "error=0" in err
    # resuming starts the bar at the episodes already done
    evaluate(libero_tasks(["libero_goal"], task_ids=[0], episodes=4), tmp_path / "r.jsonl", policy=ConstantChunkPolicy(),
             env_fn=cli_env_fn, env_options={"max_steps": 4})
    assert "4/4" in capsys.readouterr().err


def test_libero_tasks_validates_its_arguments():
    with pytest.raises(ValueError, match="did you mean 'libero_goal'"):
        libero_tasks(["libero_gaol"])
    with pytest.raises(ValueError, match="out of range for libero_goal"):
        libero_tasks(["libero_goal"], task_ids=[10])
    with pytest.raises(ValueError, match="episodes must be in 1..50"):
        libero_tasks(["libero_goal"], episodes=0)
    with pytest.raises(ValueError, match="init states must be in 0..49"):
        libero_tasks(["libero_goal"], episodes=[49, 50])
