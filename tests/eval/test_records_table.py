"""Episode log and success table (no simulator)."""
import json

import pytest

from nowwam.eval import EpisodeLog, format_table, read_records, save_table, success_table


def _rec(key, suite="libero_goal", category=None, success=True, error=None):
    return {"key": key, "suite": suite, "task": "t", "category": category, "seed": 0,
            "success": success, "steps": 1, "time_s": 0.0, "error": error}


def test_log_appends_and_drops_partial_tail(tmp_path):
    path = tmp_path / "r.jsonl"
    log = EpisodeLog(path)
    log.append(_rec("a"))
    log.append(_rec("b", error="boom"))
    with open(path, "ab") as stream:  # what a SIGKILL mid-write leaves behind
        stream.write(b'{"key": "c", "suc')
    assert [r["key"] for r in read_records(path)] == ["a", "b"]
    log = EpisodeLog(path)  # reopening drops the tail so the next line is clean
    log.append(_rec("c"))
    assert [r["key"] for r in read_records(path)] == ["a", "b", "c"]
    assert log.done_keys() == {"a", "b", "c"} and log.done_keys(include_errors=False) == {"a", "c"}
    with pytest.raises(KeyError, match="success"):
        log.append({"key": "x"})


def test_corrupt_middle_line_is_reported(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps(_rec("a")) + "\nnot json\n" + json.dumps(_rec("b")) + "\n")
    with pytest.raises(ValueError, match=":2: corrupt"):
        read_records(path)


def test_table_layout_and_numbers(tmp_path):
    records = [
        _rec("1", category="camera", success=True), _rec("2", category="camera", success=False),
        _rec("3", category="noise", success=True), _rec("4", suite="libero_10", category="robot", success=False),
        _rec("5", suite="libero_10", category="robot", error="crash", success=False),
    ]
    table = success_table(records)
    assert table["libero_goal"]["Camera"]["sr"] == 50.0 and table["libero_goal"]["Noise"]["sr"] == 100.0
    assert table["All"]["Overall"] == {"n": 5, "success": 2, "sr": 40.0}
    assert table["libero_10"]["errors"] == 1
    assert success_table(records, errors_as_failures=False)["All"]["Overall"]["n"] == 4
    text = format_table(table).splitlines()
    assert text[0].split() == ["Suite", "Camera", "Robot", "Lang.", "Light", "Bkg.", "Noise", "Layout", "Overall", "n", "errors"]
    assert [line.split()[0] for line in text[1:]] == ["libero_goal", "libero_10", "All"]
    paths = save_table(records, tmp_path)
    assert json.loads(paths["json"].read_text())["All"]["Overall"]["sr"] == 40.0
    assert paths["md"].read_text().startswith("| Suite | Camera")
    with pytest.raises(ValueError, match="unknown category"):
        success_table([_rec("x", category="weather")])
