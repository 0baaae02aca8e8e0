"""Issue 31 items 1, 4, 5: each benchmark defined once (its categories read from one list), one record builder and
one success counter, a short ``evaluate`` whose old keyword calls still work, and the chunking checked once."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from nowwam.envs.liberoplus.tasks import CATEGORIES
from nowwam.eval import EvalTask, evaluate
from nowwam.eval.benchmarks import BENCHMARKS, LIBERO, LIBERO_PLUS, ROBOCASA, EvalChoices
from nowwam.eval.metric import success_rate
from nowwam.eval.records import episode_record, skip_record
from nowwam.eval.runner import RunOptions
from nowwam.eval.table import CATEGORY_COLUMNS, success_table
from nowwam.eval.task_table import task_success_table

ROOT = Path(__file__).resolve().parents[2]


def _function_lines(path: Path, name: str) -> int:
    node = next(n for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef) and n.name == name)
    return node.end_lineno - node.lineno + 1


def test_the_liberoplus_categories_are_written_once():
    assert LIBERO_PLUS.category_labels == CATEGORIES and CATEGORY_COLUMNS is LIBERO_PLUS.categories
    literal = re.compile(r'"camera",\s*"robot",\s*"language"')
    copies = [str(p.relative_to(ROOT)) for folder in ("nowwam", "tutorials", "benchmarks") for p in (ROOT / folder).rglob("*.py")
              if literal.search(p.read_text()) and p != ROOT / "nowwam/envs/liberoplus/tasks.py"]
    assert copies == []


def test_the_cli_is_a_thin_parser_and_evaluate_is_short():
    main = (ROOT / "nowwam/eval/__main__.py").read_text()
    assert not re.search(r"args\.benchmark\s*[!=]=", main)  # no per-benchmark branch: the objects decide
    assert _function_lines(ROOT / "nowwam/eval/runner.py", "evaluate") < 80
    assert set(BENCHMARKS) == {"libero", "liberoplus", "robocasa"}


def test_env_options_come_from_the_benchmark():
    assert LIBERO.env_options(EvalChoices(image_size=64)) == {"max_steps": "standard", "settle_steps": 10,
                                                              "image_size": 64, "render_size": 64}
    plus = LIBERO_PLUS.env_options(EvalChoices(image_size=224, protocol="long", task_string="verbatim"))
    assert (plus["render_size"], plus["rollout"], plus["task_string"], plus["settle_steps"]) == \
        (256, "stored_state", "verbatim", 30)
    # LIBERO-Plus renders at 256 whatever the policy reads: its fog and glass blur are written for 256 x 256
    # frames (make_liberoplus_env refuses another size for them), and the env resizes to the image size
    small = LIBERO_PLUS.env_options(EvalChoices(image_size=64))
    assert (small["render_size"], small["image_size"]) == (256, 64)
    assert ROBOCASA.env_options(EvalChoices(image_size=224))["crop_size"] == 224
    with pytest.raises(ValueError, match="--protocol applies to LIBERO / LIBERO-Plus only"):
        ROBOCASA.env_options(EvalChoices(image_size=224, protocol="long"))


def test_one_record_builder_and_one_counter():
    task = EvalTask("libero_goal", 3, benchmark="liberoplus", name="t_light_2", category="light")
    run, skipped = episode_record(task, success=True), skip_record(task, "missing assets")
    assert list(skipped)[:len(run)] == list(run)
    records = [episode_record(task, success=True), episode_record(task), episode_record(task, error="boom")]
    counted = success_rate(records)
    assert counted == {"n": 2, "success": 1, "errors": 1, "sr": 50.0}
    assert {k: success_table(records)["All"]["Overall"][k] for k in counted} == counted
    assert task_success_table(records)["All"] == counted


def test_old_keyword_calls_and_run_options_both_work(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    import fake_env

    from nowwam.eval import ConstantChunkPolicy

    tasks = [EvalTask("libero_goal", 0, name="t0", options={"max_episode_steps": 2, "succeed_at": 1})]
    old = evaluate(tasks, tmp_path / "a.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env.fake_env_fn, progress=False)
    new = evaluate(tasks, tmp_path / "b.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env.fake_env_fn,
                   options=RunOptions(progress=False))
    assert old[0]["error"] is None and old[0]["success"] and old[0]["steps"] == new[0]["steps"] > 0, old[0]["error"]
    with pytest.raises(TypeError, match="unexpected keyword argument"):
        evaluate(tasks, tmp_path / "c.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env.fake_env_fn, progres=False)
    with pytest.raises(ValueError, match="execute 12 must be in 1..chunk_size 8"):
        evaluate(tasks, tmp_path / "d.jsonl", policy=ConstantChunkPolicy(), chunk_size=8, execute=12)


def test_the_init_state_rule_and_the_table_layout_are_the_benchmarks():
    """``--init-states`` is checked by each benchmark's own rule; the per-task table follows its ``metric``."""
    from nowwam.eval.cli import expand_init_states, init_state_ranges
    from nowwam.eval.table import SUITE_ROWS

    assert expand_init_states([init_state_ranges("48-49")], "libero") == [48, 49]
    with pytest.raises(ValueError, match="LIBERO stores 50 init states"):
        LIBERO.check_init_states(init_state_ranges("45-50"))
    with pytest.raises(ValueError, match="does not apply to --benchmark liberoplus"):
        expand_init_states([init_state_ranges("0")], "liberoplus")
    assert expand_init_states([init_state_ranges("0-3,100")], "robocasa") == [0, 1, 2, 3, 100]  # seeds, not states
    with pytest.raises(ValueError, match="unknown benchmark 'nope'"):
        expand_init_states([init_state_ranges("0")], "nope")
    assert SUITE_ROWS == tuple(LIBERO.suites)
    assert {name: b.metric for name, b in BENCHMARKS.items()} == {"libero": "per_category", "liberoplus": "per_category",
                                                                  "robocasa": "per_task"}


@pytest.mark.parametrize("benchmark", sorted(BENCHMARKS))
def test_a_per_task_table_exactly_for_a_per_task_metric(tmp_path, benchmark):
    from nowwam.eval.table import save_table

    record = episode_record(EvalTask("gr1" if benchmark == "robocasa" else "libero_goal", 0, benchmark=benchmark,
                                     name="t0", category="light" if benchmark == "liberoplus" else None), success=True)
    paths = save_table([record], tmp_path)
    assert ("by_task_txt" in paths) == (BENCHMARKS[benchmark].metric == "per_task")
