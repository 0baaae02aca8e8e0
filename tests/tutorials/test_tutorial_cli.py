"""The tutorials' command lines: --help does not train, bad values stop before any work, --hdf5 takes folders."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nowwam.training import ConfigError, ResumeConfigError
from tests.data.data_helpers import make_demo, write_libero_hdf5

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _main(module, monkeypatch, *args):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", *map(str, args)])
    module.main()


def test_custom_trainer_help_does_not_train():
    proc = subprocess.run([sys.executable, str(ROOT / "tutorials" / "custom_trainer.py"), "--help"],
                          capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--steps" in proc.stdout and "step   0" not in proc.stdout, proc.stdout


def test_train_libero_bad_override_fails_before_touching_the_out_folder(train_libero, monkeypatch, tmp_path):
    with pytest.raises(ConfigError, match=r"optim.grad_clip=-1.0: expected a finite number > 0"):
        _main(train_libero, monkeypatch, "--out", tmp_path / "out", "--cache", tmp_path / "cache",
              "optim.grad_clip=-1")
    assert not (tmp_path / "out").exists()


def test_train_libero_reads_an_hdf5_folder_and_refuses_to_resume_another_model(train_libero, monkeypatch, tmp_path,
                                                                              capsys):
    demos = tmp_path / "demos"
    demos.mkdir()
    write_libero_hdf5(demos / "a_demo.hdf5", "pick up the bowl", [make_demo(10, 0, size=16)])
    write_libero_hdf5(demos / "b_demo.hdf5", "open the drawer", [make_demo(10, 1, size=16)])
    common = ["--hdf5", demos, "--gripper", "none", "--image-size", "16", "--eval-episodes", "0", "--cache", tmp_path / "cache",
              "--out", tmp_path / "out", "train.steps=2", "train.batch_size=4", "train.ckpt_every=2"]
    _main(train_libero, monkeypatch, *common)
    assert "20 frames from 1 dataset(s), 2 task(s)" in capsys.readouterr().out
    config = (tmp_path / "out" / "config.json").read_text()
    rows = (tmp_path / "out" / "loss_curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 3, rows
    with pytest.raises(ResumeConfigError, match=r"model.expert_width: 64 -> 32") as err:
        _main(train_libero, monkeypatch, *common, "model.expert_width=32")
    assert "data " not in str(err.value)  # same files, same encoders: only the model differs
    assert (tmp_path / "out" / "config.json").read_text() == config  # not relabelled
    assert json.loads((tmp_path / "out" / "policy.json").read_text())["config"]["model"]["expert_width"] == 64
    with pytest.warns(RuntimeWarning, match="train.steps: 2 -> 3"):  # a longer budget continues the run
        _main(train_libero, monkeypatch, *common, "train.steps=3")
    rows = (tmp_path / "out" / "loss_curve.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"], rows
