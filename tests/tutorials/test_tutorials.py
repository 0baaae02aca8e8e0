"""Every tutorial runs as a script (shortened where it is heavy)."""
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TUTORIALS = ROOT / "tutorials"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
HAS_LIBERO = importlib.util.find_spec("libero") is not None


def run(script: str, *args: str, timeout: int = 900) -> str:
    proc = subprocess.run([sys.executable, str(TUTORIALS / script), *args], capture_output=True, text=True,
                          env=ENV, timeout=timeout, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def test_reuse_noiser_learns_the_toy_task():
    out = run("reuse_noiser.py", "--steps", "400")
    rate = float(re.search(r"success rate .*: (\d+)%", out).group(1))
    assert rate >= 50, out


def test_custom_trainer_loop_reduces_action_loss():
    out = run("custom_trainer.py")
    actions = [float(x) for x in re.findall(r"action (\d+\.\d+)", out)]
    assert len(actions) >= 2 and actions[-1] < 0.5 * actions[0], out


@pytest.mark.slow
@pytest.mark.skipif(not HAS_LIBERO, reason="needs the [libero] extra (CI installs it)")
def test_train_libero_end_to_end_shortened(tmp_path):
    out = run("train_libero.py", "--demos", "1", "--eval-episodes", "1", "--cache", str(tmp_path / "cache"),
              "--out", str(tmp_path / "out"), "train.steps=8", "train.ckpt_every=4", "--max-steps", "24")
    assert "[eval] success" in out
    produced = {p.name for p in (tmp_path / "out").iterdir()}
    assert {"checkpoints", "loss_curve.png", "eval_records.jsonl", "success_table.txt", "config.json"} <= produced
    assert list((tmp_path / "out" / "videos").glob("*"))
    # the LIBERO-Plus evaluation rebuilds the trained policy from the run folder
    plus = run("eval_libero_plus.py", "--run", str(tmp_path / "out"), "--suites", "libero_object",
               "--categories", "camera", "--per-category", "1", "--max-steps", "12")
    assert "Camera" in plus and (tmp_path / "out" / "liberoplus_table.txt").exists()
    # the exported policy folder loads in one call into a ready actor, with its recipe
    from nowwam.training.export import NowWAMPolicy

    policy = NowWAMPolicy.from_pretrained(tmp_path / "out" / "policy", expect={"data.image_size": 64})
    assert policy.recipe["data.render_reflections"] is False and policy.recipe["data.normalizer"] == "minmax"
    # a second run reuses the demonstrations; online and cached augmentation run in the training path
    again = run("train_libero.py", "--demos", "1", "--eval-episodes", "0", "--cache", str(tmp_path / "cache"),
                "--out", str(tmp_path / "out2"), "train.steps=2", "--augment", "online")
    assert "reusing scripted demonstrations" in again and "image augmentation: online" in again
    cached = run("train_libero.py", "--demos", "1", "--eval-episodes", "0", "--cache", str(tmp_path / "cache"),
                 "--out", str(tmp_path / "out3"), "train.steps=2", "--augment", "cached", "data.augment_variants=2")
    assert "image augmentation: cached" in cached
