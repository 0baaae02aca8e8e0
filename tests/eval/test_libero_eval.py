"""A short real run of the harness on LIBERO and LIBERO-Plus tasks -> the Table-2 layout (slow)."""
import json
from pathlib import Path

import pytest

pytest.importorskip("libero")
pytest.importorskip("liberoplus")

from nowwam.eval import EvalTask, RandomChunkPolicy, evaluate, liberoplus_eval_tasks, save_table  # noqa: E402

pytestmark = pytest.mark.slow


def test_table_from_short_real_run(tmp_path):
    tasks = [
        EvalTask("libero_goal", 0, episode=0, seed=0),
        EvalTask("libero_goal", 0, episode=1, seed=1),  # same env, next init state
        EvalTask("libero_goal", 0, category="noise", seed=2,
                 options={"perturbations": [{"type": "sensor_noise", "kind": "gaussian_blur", "severity": 4}]}),
        *liberoplus_eval_tasks(["libero_spatial"], ["camera"], limit=1, seed=3),
    ]
    env_options = {"max_steps": 5, "image_size": 32, "render_size": 48, "settle_steps": 1}
    records = evaluate(tasks, tmp_path / "r.jsonl", policy=RandomChunkPolicy(scale=0.5), env_options=env_options,
                       video_dir=tmp_path / "videos")
    assert len(records) == 4
    for record in records:
        assert record["error"] is None, record["error"]
        assert record["steps"] == 5 and record["time_s"] > 0 and Path(record["video"]).exists()
    assert records[0]["instruction"] == "open the middle drawer of the cabinet"
    assert records[3]["benchmark"] == "liberoplus" and "view" not in records[3]["instruction"]
    paths = save_table(records, tmp_path)
    lines = paths["txt"].read_text().splitlines()
    assert lines.pop(0).startswith("Setup: protocol custom (settle 1, max_steps 5) | precision n/a | instructions ")
    assert lines[0].split() == ["Suite", "Camera", "Robot", "Lang.", "Light", "Bkg.", "Noise", "Layout", "Clean", "Overall", "n", "errors"]
    rows = {line.split()[0]: line.split() for line in lines[1:]}
    assert set(rows) == {"libero_goal", "libero_spatial", "All"}
    assert rows["All"][-2:] == ["4", "0"] and rows["libero_goal"][-2] == "3"
    table = json.loads(paths["json"].read_text())
    assert table["libero_spatial"]["Camera"]["n"] == 1 and table["libero_goal"]["Clean"]["n"] == 2
    # resuming finds everything done and runs nothing
    # (the same policy: one that differs in a setting, here its scale, is another policy to the digest)
    again = evaluate(tasks, tmp_path / "r.jsonl", policy=RandomChunkPolicy(scale=0.5), env_options=env_options)
    assert again == records
