"""The evaluation harness runs RoboCasa GR1 tasks like LIBERO ones: records, resume, per-task table, stand-in caveat."""
from __future__ import annotations

import json

import pytest

from nowwam.envs.robocasa import gym_id
from nowwam.eval import HoldStatePolicy, evaluate, read_records, robocasa_tasks, save_table
from nowwam.eval.__main__ import main as eval_main


def test_protocol_episodes_and_cli_checks(capsys):
    tasks = robocasa_tasks()
    assert len(tasks) == 24 * 50 and {t.seed for t in tasks} == set(range(50))
    assert len({t.key for t in tasks}) == len(tasks)
    with pytest.raises(ValueError, match="episodes must be in 1..50"):
        robocasa_tasks(episodes=51)
    with pytest.raises(SystemExit):
        eval_main(["--results", "/tmp/x.jsonl", "--benchmark", "robocasa", "--tasks", "PnPCupToDrawer"])
    assert "did you mean 'PnPCupToDrawerClose'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_main(["--results", "/tmp/x.jsonl", "--benchmark", "robocasa", "--task-ids", "1"])


@pytest.mark.slow
def test_two_tasks_through_the_harness(robocasa_python, tmp_path):
    # one protocol name and one gym id; 4 steps each (the protocol: 720 steps, 50 seeds)
    tasks = robocasa_tasks(["PnPCanToDrawerClose", gym_id("PosttrainPnPNovelFromTrayToPotSplitA")], episodes=1)
    results = tmp_path / "r.jsonl"
    options = {"max_steps": 4, "image_size": 32, "render_size": 64, "crop_size": None, "python": robocasa_python}
    records = evaluate(tasks, results, policy=HoldStatePolicy(chunk_size=4), env_options=options, chunk_size=4,
                       execute=4, progress=False)
    assert [r["error"] for r in records] == [None, None], records
    assert [r["steps"] for r in records] == [4, 4] and not any(r["success"] for r in records)
    stand_in = records[0]["stand_in_assets"]
    assert all(r["stand_in_assets"] == stand_in for r in records)
    assert records[0]["instruction"] and records[1]["robocasa_task"] == "PosttrainPnPNovelFromTrayToPotSplitA"
    # resuming skips both (no simulator start)
    assert evaluate(tasks, results, policy=HoldStatePolicy(chunk_size=4), env_options=options, chunk_size=4,
                    execute=4, progress=False) == read_records(results)
    paths = save_table(records, tmp_path / "report")
    by_task = json.loads(paths["by_task_json"].read_text())
    assert set(by_task["tasks"]) == {"PnPCanToDrawerClose", gym_id("PosttrainPnPNovelFromTrayToPotSplitA"), "All"}
    assert by_task["stand_in_assets"] is stand_in
    setup_line, first_line = paths["txt"].read_text().splitlines()[:2]  # the setup, then the caveats
    assert setup_line == "Setup: protocol own | precision n/a | instructions task"
    assert ("STAND-IN" in first_line) is stand_in and ("STAND-IN" in paths["by_task_txt"].read_text()) is stand_in
