"""The tutorials' command lines: --help does not train, bad values stop before any work, --hdf5 takes folders."""
import json
import os
import subprocess
import sys
from pathlib import Path

from tests.data.data_helpers import make_demo, write_libero_hdf5

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, env=ENV, cwd=ROOT,
                          timeout=timeout)


def test_custom_trainer_help_does_not_train():
    proc = _run(ROOT / "tutorials" / "custom_trainer.py", "--help")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--steps" in proc.stdout and "step   0" not in proc.stdout, proc.stdout


def test_train_libero_bad_override_fails_before_touching_the_out_folder(tmp_path):
    proc = _run(ROOT / "tutorials" / "train_libero.py", "--out", tmp_path / "out", "--cache", tmp_path / "cache",
                "optim.grad_clip=-1")
    assert proc.returncode != 0
    assert "optim.grad_clip=-1.0: expected a finite number > 0" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "out").exists()


def test_train_libero_reads_an_hdf5_folder_and_refuses_to_resume_another_model(tmp_path):
    demos = tmp_path / "demos"
    demos.mkdir()
    write_libero_hdf5(demos / "a_demo.hdf5", "pick up the bowl", [make_demo(10, 0, size=16)])
    write_libero_hdf5(demos / "b_demo.hdf5", "open the drawer", [make_demo(10, 1, size=16)])
    common = ["--hdf5", demos, "--image-size", "16", "--eval-episodes", "0", "--cache", tmp_path / "cache",
              "--out", tmp_path / "out", "train.steps=2", "train.batch_size=4", "train.ckpt_every=2"]
    first = _run(ROOT / "tutorials" / "train_libero.py", *common)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-3000:]
    assert "20 frames, 2 task(s)" in first.stdout, first.stdout
    config = (tmp_path / "out" / "config.json").read_text()
    rows = (tmp_path / "out" / "loss_curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 3, rows
    other = _run(ROOT / "tutorials" / "train_libero.py", *common, "model.expert_width=32")
    assert other.returncode != 0
    assert "model.expert_width: 64 -> 32" in other.stderr, other.stderr[-3000:]
    assert (tmp_path / "out" / "config.json").read_text() == config  # not relabelled
    assert json.loads((tmp_path / "out" / "policy.json").read_text())["config"]["model"]["expert_width"] == 64
