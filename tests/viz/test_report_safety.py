"""Issue 21 item 2: the HTML report of a run folder someone sent you embeds only that folder's files
and writes nothing outside it (no simulator, no training: a run folder made by hand)."""
import base64
import json
from pathlib import Path

import pytest

from nowwam.safe_write import UnsafePathError
from nowwam.viz import write_report
from nowwam.viz.__main__ import main
from nowwam.viz.rollout import AttentionRolloutRecorder

PNG = b"\x89PNG\r\n\x1a\n"


def _records(path):
    recs = [{"key": f"k{i}", "suite": "libero_goal", "task": "t", "category": None, "seed": i, "success": i == 0,
             "steps": 3, "time_s": 0.0, "error": None} for i in range(2)]
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))


def _run(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = outside / "secret.png"
    secret.write_bytes(PNG + b"SECRET-PIXELS" * 10)
    (outside / "config.json").write_text(json.dumps({"token": "HUNTER2-CONFIG"}))
    victim = outside / "victim.txt"
    victim.write_text("precious\n")
    run = tmp_path / "run"
    (run / "videos").mkdir(parents=True)
    (run / "attention").mkdir()
    _records(run / "eval_records.jsonl")
    (run / "attention" / "ok_strip.png").write_bytes(PNG + b"fine")
    return run, secret, victim


def _b64(path):
    return base64.b64encode(Path(path).read_bytes()).decode()


def test_report_embeds_no_file_outside_the_run(tmp_path):
    run, secret, _ = _run(tmp_path)
    (run / "videos" / "leak.gif").symlink_to(secret)  # a symlinked "video"
    (run / "attention" / "linked_strip.png").symlink_to(secret)
    (run / "config.json").symlink_to(secret.parent / "config.json")
    index = [{"name": "dotdot", "calls": 1, "grid": [2, 4], "strip": "../../outside/secret.png", "video": "ok_strip.png"},
             {"name": "linked", "calls": 1, "grid": [2, 4], "strip": "linked_strip.png", "video": "/etc/hostname"}]
    (run / "attention" / "attention.json").write_text(json.dumps(index))
    page = write_report(run).read_text()
    assert _b64(secret) not in page and "HUNTER2" not in page
    assert _b64(run / "attention" / "ok_strip.png") in page  # what is inside the run is still embedded
    assert page.count("resolves outside") >= 4  # each refused file is named on the page


def test_report_writes_nothing_through_planted_links(tmp_path):
    run, _, victim = _run(tmp_path)
    (run / ".report.html.tmp").symlink_to(victim)  # the old writer's fixed temporary name
    (run / "plots").mkdir()
    (run / "plots" / "eval_episode_lengths.png").symlink_to(victim)
    with pytest.raises(UnsafePathError, match="eval_episode_lengths.png"):
        write_report(run)
    assert victim.read_text() == "precious\n"
    (run / "plots" / "eval_episode_lengths.png").unlink()
    (run / "report.html").symlink_to(victim)
    assert main(["report", str(run)]) == 2
    assert victim.read_text() == "precious\n"
    (run / "report.html").unlink()
    page = write_report(run)
    assert page.read_text().startswith("<!DOCTYPE html>") and victim.read_text() == "precious\n"


def test_a_plots_folder_linked_out_of_the_run_is_refused(tmp_path):
    run, secret, _ = _run(tmp_path)
    (run / "plots").symlink_to(secret.parent, target_is_directory=True)
    with pytest.raises(UnsafePathError, match="outside"):
        write_report(run)
    assert not (secret.parent / "eval_success.png").exists()


def test_attention_index_is_written_atomically(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "att"
    out.mkdir()
    (out / "attention.json").symlink_to(victim)
    from nowwam.eval import ConstantChunkPolicy

    recorder = AttentionRolloutRecorder(ConstantChunkPolicy(), None, 8)  # no episode: only the index is written
    with pytest.raises(UnsafePathError):
        recorder.save(out)
    assert victim.read_text() == "precious\n"
