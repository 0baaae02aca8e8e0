"""Issue 31 item 6: the renders docs/benchmarks.md states hold through ``evaluate()`` with the harness's defaults
(libero_object task 0, 64 px, a constant chunk policy, chunk 16 / execute 12, 48 steps), counted there."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip("libero")

from nowwam.eval import ConstantChunkPolicy, evaluate, libero_tasks  # noqa: E402
from nowwam.eval.episode import EpisodeRunner  # noqa: E402

pytestmark = pytest.mark.slow
DOC = Path(__file__).resolve().parents[2] / "docs" / "benchmarks.md"


def _documented() -> tuple[int, int, int]:
    """(construction, reset, episode) renders from the doc's ``evaluate()`` row."""
    row = re.search(r"^\| `evaluate\(\)` defaults[^|]*\| (\d+) \| (\d+) \| (\d+) \|", DOC.read_text(), re.M)
    assert row, "docs/benchmarks.md has no '| `evaluate()` defaults ... |' row in its renders-per-reset table"
    return tuple(int(x) for x in row.groups())


def test_the_documented_render_counts_hold_through_evaluate(tmp_path, monkeypatch):
    from robosuite.utils import binding_utils

    renders = {"n": 0, "built": []}
    render = binding_utils.MjSim.render

    def counted(self, *args, **kwargs):
        renders["n"] += 1
        return render(self, *args, **kwargs)

    build = EpisodeRunner._get_env

    def get_env(self, task):
        before = renders["n"]
        env = build(self, task)
        renders["built"].append(renders["n"] - before)  # 0 when the env of the task is reused
        return env

    monkeypatch.setattr(binding_utils.MjSim, "render", counted)
    monkeypatch.setattr(EpisodeRunner, "_get_env", get_env)
    tasks = libero_tasks(["libero_object"], task_ids=[0], episodes=2)  # episode 1 reuses the task's env
    records = evaluate(tasks, tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), progress=False,
                       env_options={"image_size": 64, "render_size": 64, "max_steps": 48})
    assert [(r["error"], r["steps"]) for r in records] == [(None, 48), (None, 48)]
    construction, reset, episode = _documented()
    assert renders["built"] == [construction, 0]
    assert renders["n"] == construction + 2 * episode
    assert reset == 2 and episode == reset + 2 * (48 // 12)  # two cameras at the reset and at steps 12, 24, 36, 48
