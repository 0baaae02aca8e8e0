"""Tables say what did not run (per category, with the files it lacks), which rollout ran, and stand-in episodes."""
import json

import pytest

from nowwam.eval.records import skip_record
from nowwam.eval.table import format_table, save_table, success_table
from nowwam.eval.task_table import result_notes, rollout_note, skipped_summary
from nowwam.eval.tasks import EvalTask


def _rec(category, success=True, **extra):
    return {"benchmark": "liberoplus", "suite": "libero_goal", "category": category, "success": success, "error": None,
            "key": f"k{category}{len(extra)}{success}", **extra}


def _skip(name, category, files):
    return skip_record(EvalTask("libero_goal", 0, benchmark="liberoplus", name=name, category=category), "missing assets", files)


def test_skipped_tasks_are_counted_apart_and_named(tmp_path):
    records = [_rec("camera", liberoplus_rollout="stored_state"),
               _skip("a_light_1", "light", ["scenes/lights/a_light_sync_modified_1.xml"]),
               _skip("a_light_2", "light", ["scenes/lights/a_light_sync_modified_2.xml"]),
               _skip("a_table_3", "background", ["textures/Wood_3.png"]),
               _rec("background", liberoplus_rollout="stored_state")]
    table = success_table(records)
    assert table["All"]["Light"] == {"n": 0, "success": 0, "errors": 0, "skipped": 2, "sr": None}
    assert table["All"]["Bkg."]["skipped"] == 1 and table["All"]["Bkg."]["sr"] == 100.0
    assert table["All"]["Overall"]["n"] == 2 and table["All"]["skipped"] == 3 and table["All"]["errors"] == 0
    text = format_table(table)
    assert text.splitlines()[0].split()[-1] == "skipped" and "- (2 skip)" in text
    assert skipped_summary(records)["light"] == {"skipped": 2, "total": 2,
                                                 "missing": {"scenes/lights/a_light_sync_modified_*.xml": 2}}
    assert skipped_summary(records)["background"]["total"] == 2
    paths = save_table(records, tmp_path, name="liberoplus_table")
    head = paths["txt"].read_text().splitlines()
    assert head[0].startswith("SKIPPED light: 2 of 2 tasks not run (missing files: scenes/lights/a_light_sync_modified_*.xml")
    assert head[1].startswith("SKIPPED background: 1 of 2 tasks not run")
    assert "SKIPPED light" in paths["md"].read_text()
    notes = json.loads(paths["notes"].read_text())
    assert notes["skipped"]["light"]["skipped"] == 2


def test_a_run_that_mixes_rollouts_is_marked(tmp_path):
    same = [_rec("robot", liberoplus_rollout="stored_state"), _rec("camera", liberoplus_rollout="stored_state")]
    assert rollout_note(same) is None and result_notes(same) == []
    mixed = same + [_rec("robot", False, liberoplus_rollout="perturbed_robot")]
    note = rollout_note(mixed)
    assert "MIXES" in note and "stored_state 2" in note and "perturbed_robot 1" in note
    assert "unrecorded 1" in rollout_note(same + [_rec("layout")])  # an old record without the field
    paths = save_table(mixed, tmp_path)
    assert paths["txt"].read_text().startswith("NOTE: this run MIXES LIBERO-Plus rollouts")


def test_stand_in_episodes_are_marked_not_comparable():
    records = [_rec("light", stand_in_assets=True), _rec("light"), _rec("camera")]
    note = result_notes(records)[0]
    assert "STAND-IN LIBERO-Plus" in note and "1 of 3" in note and "light 1" in note and "NOT comparable" in note
    assert success_table(records)["All"]["Light"]["stand_in"] == 1
    assert "(1 stand-in)" in format_table(success_table(records))


def test_eval_tasks_report_the_tasks_they_leave_out():
    pytest.importorskip("liberoplus")
    from nowwam.eval.tasks import liberoplus_eval_tasks

    skipped = []
    tasks = liberoplus_eval_tasks(["libero_goal"], ["light"], runnable_only=True, skipped=skipped)
    assert tasks == [] and len(skipped) > 200  # no light scene file ships on PyPI
    first = skipped[0]
    assert first["skipped"] == "missing assets" and first["category"] == "light"
    assert any("light_sync_modified" in f and not f.startswith("/") for f in first["missing_files"])
