"""Fault injection on training runs: kill during a save, corrupt checkpoints, NaN steps, reused and unwritable folders.

Each test breaks a run the way a crash, a bad file or a bad setting would and
checks what docs/reliability.md ("Training runs") promises.
"""
import errno
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from nowwam.training import load_checkpoint
from nowwam.training.checkpoint import CheckpointError, latest_valid_checkpoint, save_checkpoint
from nowwam.training.run_dir import RunFolderInUseError
from nowwam.training.trainer import NonFiniteError, ResumeConfigError
from tests.training.toy_run import make_trainer

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# -- 1. resume compares the config ------------------------------------------------------------
def test_resume_with_another_model_is_refused_and_nothing_is_relabelled(tmp_path):
    make_trainer(str(tmp_path), steps=2, ckpt_every=2).train()
    ckpt = tmp_path / "checkpoints" / "step_00000002.pt"
    before = ckpt.read_bytes()
    other = make_trainer(str(tmp_path), steps=4, ckpt_every=2, overrides=("model.expert_width=16", "loss.lambda_vis=0"))
    with pytest.raises(ResumeConfigError) as err:
        other.train()
    msg = str(err.value)
    assert "model.expert_width: 32 -> 16" in msg and "loss.lambda_vis: 0.5 -> 0.0" in msg, msg
    assert other.step == 0 and ckpt.read_bytes() == before
    assert _names(tmp_path / "checkpoints") == ["step_00000002.pt"]


def test_resume_with_a_longer_budget_and_other_cadences_continues(tmp_path):
    make_trainer(str(tmp_path), steps=2, ckpt_every=2).train()
    more = make_trainer(str(tmp_path), steps=3, ckpt_every=3, overrides=("train.log_every=5", "train.keep_last=4"))
    with pytest.warns(RuntimeWarning, match="train.steps: 2 -> 3"):
        run = more.train()
    assert [m["step"] for m in run] == [3]
    assert load_checkpoint(tmp_path / "checkpoints" / "step_00000003.pt")["config"]["train"]["steps"] == 3


# -- 2. a fresh run in a used folder ------------------------------------------------------------
def test_fresh_run_in_a_used_folder_refuses_or_moves_the_old_run_aside(tmp_path):
    out = tmp_path / "run"
    make_trainer(str(out), steps=4, ckpt_every=2).train()
    fresh = make_trainer(str(out), steps=2, ckpt_every=1, overrides=("train.resume=false",))
    with pytest.raises(RunFolderInUseError, match="train.used_out_dir=move_aside"):
        fresh.train()
    assert _names(out / "checkpoints") == ["step_00000002.pt", "step_00000004.pt"]
    moving = make_trainer(str(out), steps=2, ckpt_every=1,
                          overrides=("train.resume=false", "train.used_out_dir=move_aside"))
    with pytest.warns(RuntimeWarning, match="moved the previous run"):
        moving.train()
    assert moving.save().exists()
    assert _names(out / "checkpoints") == ["step_00000001.pt", "step_00000002.pt"]
    (old,) = tmp_path.glob("run.old-*")
    assert _names(old / "checkpoints") == ["step_00000002.pt", "step_00000004.pt"]


def test_keep_last_never_deletes_the_checkpoint_it_just_wrote(tmp_path):
    for step in (10, 11):
        save_checkpoint({"step": step}, tmp_path, step, keep_last=2)
    path = save_checkpoint({"step": 1}, tmp_path, 1, keep_last=2)
    assert path.exists()


# -- 3. NaN / inf steps -----------------------------------------------------------------------------
class BlowUpAt:
    """A batch transform that makes the loss overflow to inf at the given (1-based) steps."""

    def __init__(self, steps: set[int]):
        self.steps, self.trainer = steps, None

    def __call__(self, batch):
        if self.trainer.step + 1 in self.steps:
            batch = batch.clone()
            batch["observation", "latent"] = batch["observation", "latent"] * 1e30
        return batch


def _trainer_with_blow_up(out, steps, at, overrides=()):
    transform = BlowUpAt(at)
    transform.trainer = make_trainer(str(out), steps=steps, ckpt_every=2, overrides=overrides,
                                     batch_transform=transform)
    return transform.trainer


def test_nan_step_stops_with_a_clear_error_and_keeps_the_good_checkpoints(tmp_path):
    trainer = _trainer_with_blow_up(tmp_path, steps=8, at={5})
    with pytest.raises(NonFiniteError, match=r"step 5: .*train.nonfinite=skip"):
        trainer.train()
    assert _names(tmp_path / "checkpoints") == ["step_00000002.pt", "step_00000004.pt"]
    state = load_checkpoint(tmp_path / "checkpoints" / "step_00000004.pt")
    assert all(torch.isfinite(v).all() for v in state["loss"].values() if v.is_floating_point())
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())  # the bad update was not applied


def test_nan_step_is_skipped_by_option_and_counted(tmp_path):
    trainer = _trainer_with_blow_up(tmp_path, steps=6, at={3}, overrides=("train.nonfinite=skip",))
    with pytest.warns(RuntimeWarning, match="skipped the update of step 3"):
        run = trainer.train()
    assert trainer.skipped_steps == 1 and [m["skipped_steps"] for m in run] == [0, 0, 1, 1, 1, 1]
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())
    assert load_checkpoint(tmp_path / "checkpoints" / "step_00000006.pt")["skipped_steps"] == 1
    stuck = _trainer_with_blow_up(tmp_path / "stuck", steps=6, at={2, 3, 4},
                                  overrides=("train.nonfinite=skip", "train.max_nonfinite_skips=2"))
    with pytest.warns(RuntimeWarning), pytest.raises(NonFiniteError, match="3 non-finite steps in a row"):
        stuck.train()


def test_a_checkpoint_of_nonfinite_weights_is_never_written(tmp_path):
    trainer = make_trainer(str(tmp_path), steps=2, ckpt_every=2)
    trainer.train()
    with torch.no_grad():
        next(trainer.model.parameters()).fill_(float("nan"))
    trainer.step = 3
    with pytest.raises(NonFiniteError, match="refusing to write the step-3 checkpoint"):
        trainer.save()
    assert _names(tmp_path / "checkpoints") == ["step_00000002.pt"]


# -- 4. loading runs no code ------------------------------------------------------------------------
class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_crafted_pickle_checkpoint_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    make_trainer(str(tmp_path / "run"), steps=2, ckpt_every=2).train()
    evil = tmp_path / "run" / "checkpoints" / "step_00000009.pt"
    torch.save({"step": 9, "loss": _Evil(marker)}, evil)
    with pytest.raises(CheckpointError, match="step_00000009.pt"):
        load_checkpoint(evil)
    with pytest.warns(RuntimeWarning, match="step_00000009.pt"):
        path, state = latest_valid_checkpoint(tmp_path / "run" / "checkpoints")
    assert path.name == "step_00000002.pt" and state["step"] == 2
    assert not marker.exists()
    # a real checkpoint (RNG states included) loads with plain weights_only=True
    assert torch.load(path, weights_only=True)["step"] == 2


def test_numpy_task_files_load_without_unpickling_code(tmp_path):
    import numpy as np

    from nowwam.safe_load import load_with_numpy_arrays

    torch.save(np.zeros((3, 4)), tmp_path / "ok.pruned_init")
    assert load_with_numpy_arrays(tmp_path / "ok.pruned_init").shape == (3, 4)
    torch.save([_Evil(tmp_path / "pwned")], tmp_path / "evil.pruned_init")
    with pytest.raises(Exception, match="Unsupported global"):
        load_with_numpy_arrays(tmp_path / "evil.pruned_init")
    assert not (tmp_path / "pwned").exists()


# -- 5. corrupt newest checkpoint, kill during a save ----------------------------------------------
def test_corrupt_newest_checkpoint_falls_back_to_the_newest_valid_one(tmp_path):
    make_trainer(str(tmp_path), steps=4, ckpt_every=2).train()
    newest = tmp_path / "checkpoints" / "step_00000004.pt"
    newest.write_bytes(newest.read_bytes()[:1000])  # truncated, as by a failing disk
    resumed = make_trainer(str(tmp_path), steps=4, ckpt_every=2)
    with pytest.warns(RuntimeWarning, match="step_00000004.pt"):
        assert resumed.maybe_resume()
    assert resumed.step == 2
    assert _names(tmp_path / "checkpoints") == ["step_00000002.pt", "step_00000004.pt.corrupt"]
    assert [m["step"] for m in resumed.train()] == [3, 4]


KILL_DURING_SAVE = textwrap.dedent("""
    import os, signal, sys, torch
    from nowwam.training import checkpoint
    from tests.training.toy_run import make_trainer
    trainer = make_trainer(sys.argv[1], steps=4, ckpt_every=2)
    real_save = torch.save
    def dying_save(obj, f):  # the second checkpoint dies half-written
        if obj["step"] == 4:
            f.write(b"PK half a zip file")
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        real_save(obj, f)
    checkpoint.torch.save = dying_save
    trainer.train()
""")


def test_kill_during_a_save_keeps_the_old_checkpoint_and_the_temp_file_is_cleaned_at_start(tmp_path):
    proc = subprocess.run([sys.executable, "-c", KILL_DURING_SAVE, str(tmp_path)], env=ENV, cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    names = _names(tmp_path / "checkpoints")
    assert len(names) == 2 and names[0].startswith(".step_00000004.pt.") and names[1] == "step_00000002.pt", names
    resumed = make_trainer(str(tmp_path), steps=4, ckpt_every=2)
    with pytest.warns(RuntimeWarning, match="removed 1 temp file"):
        resumed.start()
    assert resumed.step == 2 and _names(tmp_path / "checkpoints") == ["step_00000002.pt"]


# -- 7. writability, full disk, the whole loss curve ---------------------------------------------------
def test_an_unwritable_out_folder_fails_at_start_naming_it(tmp_path):
    (tmp_path / "a_file").write_text("")
    trainer = make_trainer(str(tmp_path / "a_file" / "run"), steps=2, ckpt_every=2)
    with pytest.raises(PermissionError, match="a_file/run is not writable"):
        trainer.train()
    assert trainer.step == 0


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders; the a_file case covers root")
def test_a_read_only_out_folder_fails_at_start(tmp_path):
    tmp_path.chmod(0o500)
    try:
        trainer = make_trainer(str(tmp_path / "run"), steps=2, ckpt_every=2)
        with pytest.raises(PermissionError, match="not writable"):
            trainer.train()
    finally:
        tmp_path.chmod(0o700)


def test_a_full_disk_error_names_the_checkpoint_file(tmp_path, monkeypatch):
    from nowwam.training import checkpoint

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.torch, "save", full)
    trainer = make_trainer(str(tmp_path), steps=2, ckpt_every=2)
    with pytest.raises(OSError, match=r"could not write .*step_00000002\.pt: No space left on device"):
        trainer.train()
    assert _names(tmp_path / "checkpoints") == []  # no temp file left either


def test_the_loss_csv_covers_the_whole_run_across_a_resume_without_duplicate_steps(tmp_path):
    first = make_trainer(str(tmp_path), steps=5, ckpt_every=2)
    before = {m["step"]: m["loss"] for m in first.train()}
    (tmp_path / "checkpoints" / "step_00000005.pt").unlink()  # as if killed after logging step 5
    second = make_trainer(str(tmp_path), steps=6, ckpt_every=2)
    with pytest.warns(RuntimeWarning, match="train.steps: 5 -> 6"):
        second.train()
    rows = second.metrics.read()
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert rows[4]["loss"] == pytest.approx(before[5], rel=1e-6)  # step 5 redone identically


def test_a_checkpoint_from_before_tensor_rng_states_still_resumes(tmp_path):
    import numpy as np

    make_trainer(str(tmp_path), steps=2, ckpt_every=2).train()
    path = tmp_path / "checkpoints" / "step_00000002.pt"
    state = torch.load(path, weights_only=True)
    state["rng"]["numpy"] = np.random.get_state()  # the old layout: a tuple holding an ndarray
    torch.save(state, path)
    resumed = make_trainer(str(tmp_path), steps=2, ckpt_every=2)
    assert resumed.maybe_resume() and resumed.step == 2


@pytest.mark.parametrize("block, value", [
    ("rng.torch", torch.zeros(3)), ("rng.numpy", {"name": "MT19937", "keys": torch.zeros(2)}),
    ("rng.python", "not a state"), ("rng", [1, 2]), ("sampler", {"seed": "seven"}), ("sampler", {"draws": 1}),
    ("step", "two"), ("scheduler", None),
])
def test_a_bad_rng_or_sampler_block_falls_back_to_the_previous_checkpoint(tmp_path, block, value):
    make_trainer(str(tmp_path), steps=4, ckpt_every=2).train()
    newest = tmp_path / "checkpoints" / "step_00000004.pt"
    state = torch.load(newest, weights_only=True)
    *parents, leaf = block.split(".")
    node = state
    for key in parents:
        node = node[key]
    node[leaf] = value
    torch.save(state, newest)  # loadable, but one block is broken
    resumed = make_trainer(str(tmp_path), steps=4, ckpt_every=2)
    with pytest.warns(RuntimeWarning, match=rf"step_00000004.pt.*{leaf}"):
        assert resumed.maybe_resume()
    assert resumed.step == 2
    assert _names(tmp_path / "checkpoints") == ["step_00000002.pt", "step_00000004.pt.corrupt"]


def test_a_checkpoint_lacking_trainer_state_falls_back_to_the_previous_one(tmp_path):
    make_trainer(str(tmp_path), steps=4, ckpt_every=2).train()
    torch.save({"step": 4}, tmp_path / "checkpoints" / "step_00000004.pt")
    resumed = make_trainer(str(tmp_path), steps=4, ckpt_every=2)
    with pytest.warns(RuntimeWarning, match=r"step_00000004.pt.*lacks \['config'"):
        assert resumed.maybe_resume()
    assert resumed.step == 2


def test_rows_of_a_run_killed_before_its_first_checkpoint_are_dropped(tmp_path):
    from nowwam.training.metrics_log import MetricsSink

    log = MetricsSink(tmp_path)
    for step in (1, 2, 3):
        log.log_train({"step": step, "loss": 9.0})
    trainer = make_trainer(str(tmp_path), steps=2, ckpt_every=2)
    trainer.train()
    assert [r["step"] for r in trainer.metrics.read()] == [1, 2]
    assert all(r["loss"] != 9.0 for r in trainer.metrics.read())


def test_resume_with_other_data_is_refused(tmp_path):
    first = make_trainer(str(tmp_path), steps=2, ckpt_every=2)
    first.data_identity = {"dataset": "abc123", "encoders": {"image_size": 64}}
    first.train()
    other = make_trainer(str(tmp_path), steps=4, ckpt_every=2)
    other.data_identity = {"dataset": "abc123", "encoders": {"image_size": 128}}
    with pytest.raises(ResumeConfigError, match=r"data encoders: \{'image_size': 64\} -> \{'image_size': 128\}"):
        other.train()
    same = make_trainer(str(tmp_path), steps=3, ckpt_every=3)
    same.data_identity = {"dataset": "abc123", "encoders": {"image_size": 64}}
    with pytest.warns(RuntimeWarning, match="train.steps"):
        assert [m["step"] for m in same.train()] == [3]
