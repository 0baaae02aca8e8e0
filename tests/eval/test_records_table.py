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
    # the errored episode is not a failure: 2 successes over 4 completed, 1 error beside them
    assert table["All"]["Overall"] == {"n": 4, "success": 2, "errors": 1, "sr": 50.0}
    assert table["libero_10"]["errors"] == 1 and table["libero_10"]["Robot"] == {"n": 1, "success": 0, "errors": 1, "sr": 0.0}
    text = format_table(table).splitlines()
    assert text[0].split() == ["Suite", "Camera", "Robot", "Lang.", "Light", "Bkg.", "Noise", "Layout", "Overall", "n", "errors"]
    assert [line.split()[0] for line in text[1:]] == ["libero_goal", "libero_10", "All"]
    assert "0.0 (1 err)" in text[2] and text[2].split()[-2:] == ["1", "1"]
    paths = save_table(records, tmp_path)
    assert json.loads(paths["json"].read_text())["All"]["Overall"]["sr"] == 50.0
    assert paths["md"].read_text().startswith("| Suite | Camera")
    with pytest.raises(ValueError, match="unknown category"):
        success_table([_rec("x", category="weather")])


def test_an_error_is_never_folded_into_a_rate():
    # issue 12 item 15: a category cell showed 0.0 from a single missing-asset error
    records = [_rec("a", category="camera", success=True),
               _rec("b", category="background", success=False, error="MissingAssetsError: textures/x.png")]
    table = success_table(records)
    assert table["All"]["Bkg."] == {"n": 0, "success": 0, "errors": 1, "sr": None}
    assert table["All"]["Overall"]["sr"] == 100.0 and table["All"]["errors"] == 1
    md = [[c.strip() for c in line.strip("|").split("|")] for line in format_table(table, markdown=True).splitlines()]
    row = dict(zip(md[0], md[-1]))
    assert row["Bkg."] == "- (1 err)" and row["Camera"] == "100.0"


def test_reading_keeps_the_last_record_per_key(tmp_path):
    # issue 12 item 11: a retried error left a stale line, a table rebuilt from the file double-counted
    path = tmp_path / "r.jsonl"
    log = EpisodeLog(path)
    log.append(_rec("a", success=False, error="boom"))
    log.append(_rec("b", success=True))
    log.append(_rec("a", success=True))
    records = read_records(path)
    assert [(r["key"], r["success"], r["error"]) for r in records] == [("a", True, None), ("b", True, None)]
    assert len(read_records(path, latest=False)) == 3
    assert success_table(records)["All"]["Overall"] == {"n": 2, "success": 2, "errors": 0, "sr": 100.0}
    assert log.done_keys(include_errors=False) == {"a", "b"}
