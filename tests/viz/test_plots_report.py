"""Plots and the HTML report from a real tiny run (Trainer + CSVLogger + harness records + attention maps)."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from nowwam.viz import load_records, plot_training, write_report
from nowwam.viz.__main__ import main

sys.path.insert(0, str(Path(__file__).parent))
from tiny_run import camera_tasks, make_run, perturbable_env_fn  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("run") / "run")


def _png(path):
    image = Image.open(path)
    assert image.format == "PNG" and image.width > 200 and image.height > 150
    colours = image.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colours is None or len(colours) > 10  # not a blank canvas
    return image


def test_rollout_maps_one_per_replanning_step(run):
    run_dir, records, recorder = run
    assert len(recorder.episodes) == len(records) == 4
    for episode, record in zip(recorder.episodes, records):
        assert episode.steps == list(range(0, record["steps"], 12))  # replanned every 12 executed actions
        assert episode.frames[0].shape == (3, 32, 64)
        assert episode.maps[0].grid == (2, 4)
    index = json.loads((run_dir / "attention" / "attention.json").read_text())
    assert [e["calls"] for e in index] == [len(e.maps) for e in recorder.episodes]
    for entry in index:
        _png(run_dir / "attention" / entry["strip"])
        assert (run_dir / "attention" / entry["video"]).stat().st_size > 0


def test_names_alike_once_made_safe_keep_every_episode(run, tmp_path):
    # issue 21 item 7: "a/b" and "a_b" were saved to one file, the second episode's maps replaced the first's
    recorder = run[2]
    index = recorder.save(tmp_path / "att", names=["a/b", "a_b", "x", "y"])
    assert len({e["strip"] for e in index}) == len({e["video"] for e in index}) == 4
    assert all((tmp_path / "att" / e["strip"]).is_file() for e in index)


def test_record_attention_rebuilds_the_run_policy(run, tmp_path, capsys):
    from nowwam.viz.rollout import record_attention

    entries = record_attention(run[0], camera_tasks(1, ()), tmp_path / "att", env_fn=perturbable_env_fn,
                               layers=[1], head=0)
    assert len(entries) == 1 and entries[0]["calls"] == 1
    _png(tmp_path / "att" / entries[0]["strip"])
    assert main(["attention", str(tmp_path / "not_a_run")]) == 2
    assert "policy.json not found" in capsys.readouterr().err


def test_eval_plots_command(run, capsys):
    run_dir = run[0]
    assert main(["plots", "--records", str(run_dir / "eval_records.jsonl"), "--out", str(run_dir / "p")]) == 0
    for name in ("eval_success.png", "eval_episode_lengths.png", "eval_success_vs_level.png"):
        _png(run_dir / "p" / name)
    assert "success_vs_level" in capsys.readouterr().out


def test_training_plot_reads_the_csv_logs(run):
    path = plot_training(run[0], run[0] / "curves.png")
    _png(path)


def test_missing_and_corrupt_records_give_clear_errors(run, tmp_path, capsys):
    assert main(["plots", "--records", str(tmp_path / "nope.jsonl")]) == 2
    assert "no evaluation records at" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    lines = (run[0] / "eval_records.jsonl").read_text().splitlines()
    bad.write_text(lines[0] + "\n{not json\n" + lines[1] + "\n")
    assert main(["plots", "--records", str(bad)]) == 2
    assert "bad.jsonl:2: corrupt record" in capsys.readouterr().err
    bad.write_text(json.dumps({"suite": "libero_goal", "success": True}) + "\n")
    with pytest.raises(ValueError, match=r"lacks fields \['steps'\]"):
        load_records(bad)
    copy = tmp_path / "run"
    shutil.copytree(run[0], copy)
    (copy / "eval_records.jsonl").write_text("{broken\n")
    with pytest.raises(ValueError, match="corrupt record"):
        write_report(copy)
    (copy / "loss_curve.csv").write_text("step,lr\n1,0.1\noops\n2,0.1\n")  # the trainer's metrics file
    assert main(["training", str(copy)]) == 2
    assert "loss_curve.csv:3: corrupt metrics line" in capsys.readouterr().err
    for name in ("loss_curve.csv", "eval_curve.csv"):  # an older run: CSVLogger output only
        (copy / name).unlink(missing_ok=True)
    scalar = next((copy / "logs").rglob("lr.csv"))
    scalar.write_text("1,0.1\noops\n")
    assert main(["training", str(copy)]) == 2
    assert "lr.csv:2: corrupt scalar line" in capsys.readouterr().err
    assert main(["training", str(tmp_path)]) == 2
    assert "no training logs under" in capsys.readouterr().err


def test_report_renders_in_headless_chromium(run, tmp_path):
    run_dir = run[0]
    assert main(["report", str(run_dir)]) == 0
    page = run_dir / "report.html"
    text = page.read_text()
    # one self-contained file: curves, 3 eval plots, 3 attention strips; 3 rollout + 3 attention animations
    assert "file:" not in text and text.count("data:image/png;base64,") == 7
    assert text.count("data:image/gif;base64,") + text.count("data:video/mp4;base64,") == 6
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (README set-up: apt-get install chromium)")
    flags = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--hide-scrollbars", "--window-size=1200,2400"]
    dom = subprocess.run(flags + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120).stdout
    assert "NowWAM run report" in dom
    for section in ('id="config"', 'id="data"', 'id="model"', 'id="curves"', 'id="success"', 'id="attention"'):
        assert section in dom
    assert "<td>libero_goal</td><td>50.0</td>" in dom and "<td>75.0</td>" in dom  # Camera 1/2, Overall 3/4
    assert f"{json.loads((run_dir / 'run_info.json').read_text())['parameters'] / 1e6:.3f} M" in dom
    shot = tmp_path / "shot.png"
    subprocess.run(flags + [f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120, check=True)
    image = _png(shot)
    assert image.size == (1200, 2400)
