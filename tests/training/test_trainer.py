import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nowwam.training import PRESETS, ExperimentConfig, apply_overrides, latest_checkpoint, load_checkpoint
from nowwam.training.checkpoint import atomic_save, save_checkpoint
from tests.training.toy_run import make_trainer

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _losses(stdout: str) -> dict[int, float]:
    lines = [line for line in stdout.splitlines() if line.startswith("{")]  # skip library log lines
    return {d["step"]: d["loss"] for d in map(json.loads, lines)}


def test_training_reduces_loss_and_tracks_ema(tmp_path):
    trainer = make_trainer(str(tmp_path), steps=30)
    run = trainer.train()
    for key, ratio in (("loss", 0.85), ("action_mse", 0.6)):
        first = sum(m[key] for m in run[:5]) / 5
        last = sum(m[key] for m in run[-5:]) / 5
        assert last < ratio * first, (key, first, last)
    assert run[0]["lr"] < run[5]["lr"]  # warm-up
    ema_w = next(trainer.ema.module.parameters())
    live_w = next(trainer.model.parameters())
    assert not torch.equal(ema_w, live_w)


def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    steps = 12
    ref = subprocess.run([sys.executable, str(HERE / "toy_run.py"), str(tmp_path / "ref"), str(steps)],
                         capture_output=True, text=True, env=ENV, check=True)
    reference = _losses(ref.stdout)
    assert len(reference) == steps
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, str(HERE / "toy_run.py"), str(out), str(steps), "3", "0.3"],
                            stdout=subprocess.PIPE, text=True, env=ENV)
    seen = {}
    for line in proc.stdout:
        if not line.startswith("{"):
            continue
        d = json.loads(line)
        seen[d["step"]] = d["loss"]
        if d["step"] == 7:  # checkpoints at 3 and 6 exist; 7 is lost
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert latest_checkpoint(out / "checkpoints").name == "step_00000006.pt"
    assert not list((out / "checkpoints").glob("*.tmp"))
    resumed = subprocess.run([sys.executable, str(HERE / "toy_run.py"), str(out), str(steps), "3"],
                             capture_output=True, text=True, env=ENV, check=True)
    after = _losses(resumed.stdout)
    assert sorted(after) == list(range(7, steps + 1))
    for step in range(1, 8):
        assert seen[step] == pytest.approx(reference[step], rel=0, abs=0), step
    for step in range(7, steps + 1):
        assert after[step] == pytest.approx(reference[step], rel=1e-6, abs=1e-7), step
    # keep-last-N
    assert len(list((out / "checkpoints").glob("step_*.pt"))) == 2


def test_two_gloo_processes_match_one_process(tmp_path):
    steps = 4
    one = subprocess.run([sys.executable, str(HERE / "toy_run.py"), str(tmp_path / "one"), str(steps)],
                         capture_output=True, text=True, env=ENV, check=True)
    two = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
         str(HERE / "toy_run.py"), str(tmp_path / "two"), str(steps)],
        capture_output=True, text=True, env=ENV, timeout=300,
    )
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = _losses(one.stdout), _losses(two.stdout)
    assert sorted(a) == sorted(b) == list(range(1, steps + 1))
    for step in a:
        assert b[step] == pytest.approx(a[step], rel=1e-5, abs=1e-6), (step, a[step], b[step])


def test_checkpoint_atomic_write_never_leaves_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "ck.pt"
    atomic_save({"a": 1}, path)

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        atomic_save({"a": 2}, path)
    monkeypatch.undo()
    assert load_checkpoint(path) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]
    for step in range(5):
        save_checkpoint({"s": step}, tmp_path / "c", step, keep_last=2)
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["step_00000003.pt", "step_00000004.pt"]
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")


def test_presets_and_overrides_round_trip():
    authors = PRESETS["libero_authors"]()
    assert (authors.model.keep_double, authors.model.keep_single, authors.model.expert_width) == (5, 10, 1024)
    assert (authors.optim.warmup_steps, authors.train.steps, authors.train.batch_size) == (2110, 42210, 64)
    assert PRESETS["robocasa_authors"]().model.head == "flow"
    cfg = apply_overrides(PRESETS["cpu_default"](), ["loss.visual_target=future", "loss.target_offset=16",
                                                     "train.bf16=false", "optim.betas=[0.9,0.95]"])
    again = ExperimentConfig.from_dict(json.loads(cfg.to_json()))
    assert again == cfg and again.optim.betas == (0.9, 0.95)
    with pytest.raises(ValueError, match="true/false"):
        apply_overrides(cfg, ["train.bf16=3"])


def test_a_backbone_lr_scale_moves_the_backbone_less_than_the_expert(tmp_path):
    # optim.backbone_lr_scale: the pretrained prior trains at a fraction of the fresh expert's rate
    trainer = make_trainer(str(tmp_path / "scaled"), steps=4, overrides=("optim.backbone_lr_scale=0.1",))
    groups = trainer.optimizer.param_groups
    assert len(groups) == 2 and groups[1]["lr"] == pytest.approx(0.1 * groups[0]["lr"])
    backbone_ids = {id(p) for p in trainer.model.backbone.parameters()}
    assert {id(p) for p in groups[1]["params"]} == backbone_ids
    assert not backbone_ids & {id(p) for p in groups[0]["params"]}
    run = trainer.train()
    assert run[-1]["lr"] == pytest.approx(groups[0]["lr"])  # the logged rate is the expert's
    # the warm-up / schedule scales both groups alike
    assert groups[1]["lr"] == pytest.approx(0.1 * groups[0]["lr"])
    assert len(make_trainer(str(tmp_path / "plain"), steps=1).optimizer.param_groups) == 1


@pytest.mark.parametrize("bad", ["0", "-0.5", "1.5"])
def test_a_backbone_lr_scale_outside_0_1_is_refused(bad):
    with pytest.raises(ValueError, match="backbone_lr_scale"):
        apply_overrides(ExperimentConfig(), [f"optim.backbone_lr_scale={bad}"])
