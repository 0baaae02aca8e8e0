"""SIGTERM / SIGINT stop a training run at a step boundary with a checkpoint; a rerun says it resumes (issue 11)."""
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from nowwam.training import latest_checkpoint, load_checkpoint
from nowwam.training.stop_signals import TrainingInterrupted, stop_on_signals

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
SCRIPT = str(HERE / "toy_signal_run.py")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_saves_the_step_it_stopped_at_and_a_rerun_says_it_resumes(tmp_path, signum):
    out = tmp_path / "run"
    # checkpoints every 50 steps: without the signal handling the newest one would be none at all
    proc = subprocess.Popen([sys.executable, SCRIPT, str(out), "40", "50", "0.2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)
    for line in proc.stdout:
        if line.startswith("{") and json.loads(line).get("batch_for_step") == 4:
            proc.send_signal(signum)  # in the middle of step 4: the run stops after it
            break
    rest, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err  # the documented code, no traceback
    assert "Traceback" not in err, err
    assert f"stopped by {signal.Signals(signum).name} at step 4" in err, err
    assert '"done"' not in rest  # train() raised: the script did not go on as if it had finished
    ckpt = latest_checkpoint(out / "checkpoints")
    assert ckpt is not None and ckpt.name == "step_00000004.pt"
    assert load_checkpoint(ckpt)["step"] == 4
    assert not list((out / "checkpoints").glob("*.tmp"))

    rerun = subprocess.run([sys.executable, SCRIPT, str(out), "6", "50", "0"], capture_output=True, text=True,
                           env=ENV, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert f"resuming from step 4 ({ckpt})" in rerun.stderr
    batches = [json.loads(x)["batch_for_step"] for x in rerun.stdout.splitlines() if "batch_for_step" in x]
    assert batches == [5, 6]
    assert '{"done": 6}' in rerun.stdout


def test_handlers_are_restored_and_left_alone_outside_the_main_thread():
    before = signal.getsignal(signal.SIGTERM)
    with stop_on_signals() as stop:
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before and not stop.requested

    seen = {}

    def in_a_thread():
        with stop_on_signals():
            seen["handler"] = signal.getsignal(signal.SIGTERM)

    t = threading.Thread(target=in_a_thread)
    t.start()
    t.join()
    assert seen["handler"] is before


def test_training_interrupted_exits_with_the_shell_code_and_names_the_checkpoint():
    stop = TrainingInterrupted(signal.SIGTERM, 12, Path("/runs/a/checkpoints/step_00000012.pt"))
    assert isinstance(stop, SystemExit) and stop.code == 143
    assert "SIGTERM at step 12" in str(stop) and "step_00000012.pt" in str(stop)
