"""Every tutorial runs as a script (shortened where it is heavy)."""
import importlib.util
import os
import re
import shutil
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


HAS_DMC = importlib.util.find_spec("dm_control") is not None


@pytest.mark.slow
@pytest.mark.skipif(not HAS_DMC, reason="needs dm_control (the [libero] extra; CI installs it)")
def test_reuse_noiser_on_dm_control_reacher_shortened():
    out = run("reuse_noiser.py", "--demos", "4", "--demo-time-limit", "0.4", "--steps", "20", "--eval-episodes", "2",
              "--time-limit", "1.0", "--image-size", "32", timeout=300)
    assert "[demos] 4 episodes, 80 frames" in out, out
    rows = dict(re.findall(r"^(expert \(privileged state\)|flow-matching BC \(clean\)|MSE regression BC)\s+"
                           r"(\d+\.\d) ± \d+\.\d\s+\d+%", out, flags=re.M))
    assert len(rows) == 3, out  # the expert and both policies were evaluated in the simulator
    assert 0 < float(rows["expert (privileged state)"]) <= 50, out  # the expert touches the target within 50 steps
    assert all(0 <= float(v) <= 50 for v in rows.values()), out


def test_reuse_noiser_rejects_bad_flags_without_training(capsys):
    spec = importlib.util.spec_from_file_location("reuse_noiser", TUTORIALS / "reuse_noiser.py")
    tutorial = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tutorial)  # defines things only; main() is not called
    for flags, message in [(["--eval-episodes", "0"], "--eval-episodes: must be an integer >= 1"),
                           (["--demo-noise", "nan"], "--demo-noise: must be a finite number >= 0"),
                           (["--flow-prediction", "x"], "invalid choice")]:
        with pytest.raises(SystemExit) as exit_info:
            tutorial.main(flags)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_custom_trainer_loop_reduces_action_loss():
    out = run("custom_trainer.py")
    actions = [float(x) for x in re.findall(r"action (\d+\.\d+)", out)]
    assert len(actions) >= 2 and actions[-1] < 0.5 * actions[0], out


NEEDS_LIBERO = pytest.mark.skipif(not HAS_LIBERO, reason="needs the [libero] extra (CI installs it)")


@pytest.fixture(scope="session")
def shortened_run(tmp_path_factory) -> tuple[Path, str]:
    """One shortened ``train_libero.py`` run (1 demonstration, 8 steps, 1 episode): its cache, run folder and output.

    Built once for the whole ``pytest -n`` session: the first worker that needs it runs it under a
    lock in the folder the workers share; the others wait for it, then read the same folder. The
    tests below only read the run (the later runs write their own ``--out``).
    """
    from nowwam.folder_lock import exclusive

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent  # one base folder per worker, under one per session
    root = shared / "train_libero_shortened"
    done = root / "stdout.txt"
    with exclusive(root, "the shortened tutorial run"):
        if not done.exists():
            root.mkdir(exist_ok=True)
            out = run("train_libero.py", "--demos", "1", "--eval-episodes", "1", "--cache", str(root / "cache"),
                      "--out", str(root / "out"), "train.steps=8", "train.ckpt_every=4", "--max-steps", "24")
            done.write_text(out)
    return root, done.read_text()


@pytest.mark.slow
@NEEDS_LIBERO
def test_train_libero_end_to_end_shortened(shortened_run):
    root, out = shortened_run
    assert "[eval] success" in out
    produced = {p.name for p in (root / "out").iterdir()}
    assert {"checkpoints", "loss_curve.png", "eval_records.jsonl", "success_table.txt", "config.json"} <= produced
    assert list((root / "out" / "videos").glob("*"))
    # plots beside the table, attention maps of the evaluation and the one-file report (nowwam.viz)
    assert {"report.html", "run_info.json", "eval_success.png", "eval_episode_lengths.png"} <= produced
    assert (root / "out" / "attention" / "attention.json").exists() and "[report]" in out
    # the exported policy folder loads in one call into a ready actor, with its recipe
    from nowwam.training.export import NowWAMPolicy

    policy = NowWAMPolicy.from_pretrained(root / "out" / "policy", expect={"data.image_size": 64})
    assert policy.recipe["data.render_reflections"] is False and policy.recipe["data.normalizer"] == "minmax"


@pytest.mark.slow
@NEEDS_LIBERO
def test_the_liberoplus_evaluation_rebuilds_the_trained_policy_from_the_run(shortened_run, tmp_path):
    root, _ = shortened_run
    shutil.copytree(root / "out", tmp_path / "out", symlinks=True)  # it writes its table into the run folder
    plus = run("eval_libero_plus.py", "--run", str(tmp_path / "out"), "--suites", "libero_object",
               "--categories", "camera", "--per-category", "1", "--max-steps", "12")
    assert "Camera" in plus and (tmp_path / "out" / "liberoplus_table.txt").exists()


@pytest.mark.slow
@NEEDS_LIBERO
@pytest.mark.parametrize("augment", ["online", "cached"])
def test_a_second_run_reuses_the_demonstrations_with_augmentation(shortened_run, tmp_path, augment):
    """Online and cached augmentation run in the training path, on the first run's demonstrations."""
    root, _ = shortened_run
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache", cache, symlinks=True)  # the latent cache of "cached" is written here
    extra = ["data.augment_variants=2"] if augment == "cached" else []
    again = run("train_libero.py", "--demos", "1", "--eval-episodes", "0", "--cache", str(cache),
                "--out", str(tmp_path / "out"), "train.steps=2", "--augment", augment, *extra)
    assert "reusing scripted demonstrations" in again and f"image augmentation: {augment}" in again
