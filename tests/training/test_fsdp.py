"""FSDP2 on CPU with 2 gloo processes: gradients, losses against one process, crash/resume, corrupt checkpoints.

The runs are ``tests/training/toy_run.py`` (the trainer tests' tiny run) under
``torch.distributed.run`` with ``train.parallel=fsdp``; the one-process
reference runs in this process.
"""
import json
import os
import pickle
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nowwam.training import ExperimentConfig, apply_overrides
from nowwam.training.checkpoint import CheckpointError, clean_stale_temp_files, latest_valid_checkpoint, load_checkpoint
from nowwam.training.checkpoint_sharded import check_sharded_checkpoint, read_dcp_metadata
from nowwam.training.config import resume_conflicts
from tests.training.toy_run import make_trainer

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
STEPS, EVERY = 12, 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(script: Path, *args: str, nproc: int = 2, **env: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", f"--master_port={_free_port()}",
           str(script), *args]
    return subprocess.run(cmd, capture_output=True, text=True, env={**ENV, **env}, cwd=ROOT, timeout=300)


def _lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def _losses(stdout: str) -> dict[int, float]:
    return {d["step"]: d["loss"] for d in _lines(stdout) if "step" in d}


def _ema(stdout: str) -> list[float]:
    return next(d["ema"] for d in _lines(stdout) if "ema" in d)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One process, the same global batch: losses of every step and the final EMA weights' sums."""
    trainer = make_trainer(str(tmp_path_factory.mktemp("one")), STEPS, EVERY)
    losses = {}
    while trainer.step < STEPS:
        loss = trainer.train_step()["loss"]
        losses[trainer.step] = loss
    flat = torch.cat([p.detach().flatten() for p in trainer.ema.module.parameters()])
    return losses, [float(flat.sum()), float(flat.abs().sum())]


@pytest.fixture(scope="module")
def crashed_then_resumed(tmp_path_factory):
    """An FSDP run killed in the middle of its step-9 save; its newest checkpoint then corrupted; resumed."""
    out = tmp_path_factory.mktemp("fsdp") / "run"
    fsdp = {"TOY_OVERRIDES": "train.parallel=fsdp train.grad_accum=2"}  # micro-batches: same gradient
    crashed = _torchrun(HERE / "toy_run.py", str(out), str(STEPS), str(EVERY), TOY_CRASH_IN_SAVE="9", **fsdp)
    assert crashed.returncode != 0, "the run was meant to die in its step-9 save"
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    shard = out / "checkpoints" / "step_00000006.dcp" / "__1_0.distcp"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size: only the checksum sees it
    shard.write_bytes(bytes(data))
    resumed = _torchrun(HERE / "toy_run.py", str(out), str(STEPS), str(EVERY), TOY_START="1", TOY_EMA="1", **fsdp)
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    return out, names, _losses(crashed.stdout), resumed


@pytest.mark.slow
def test_sharded_gradients_equal_the_unsharded_model_with_the_two_pass_attention():
    run = _torchrun(HERE / "fsdp_grads.py")
    assert run.returncode == 0, run.stderr[-4000:]
    results = {d["setting"]: d for d in _lines(run.stdout)}
    assert len(results) == 4, run.stdout
    for name, r in results.items():
        assert r["worst_rel"] < 1e-5, (name, r)
    # without the visual loss the last backbone block feeds the loss only through its recorded K/V
    # (the case shard_nowwam keeps gathered): its key/value weights must still get their gradient
    no_vis = results["generic expert, no visual loss"]["no_grad"]
    assert "backbone.transformer.single_transformer_blocks.1.attn.to_qkv_mlp_proj.weight" not in no_vis
    assert "backbone.transformer.proj_out.weight" in no_vis


@pytest.mark.slow
def test_two_fsdp_processes_match_one_process(reference, crashed_then_resumed):
    ref_losses, ref_ema = reference
    _, _, before_crash, resumed = crashed_then_resumed
    assert sorted(before_crash) == list(range(1, 9))
    after = _losses(resumed.stdout)
    for step, loss in {**before_crash, **after}.items():
        assert loss == pytest.approx(ref_losses[step], rel=1e-5, abs=1e-6), step
    assert _ema(resumed.stdout) == pytest.approx(ref_ema, rel=1e-5)  # the sharded EMA survived the resume
    # the sharded checkpoint read whole in one process (bundles, export): the same EMA weights
    state = load_checkpoint(crashed_then_resumed[0] / "checkpoints" / "step_00000012.dcp")
    flat = torch.cat([v.flatten() for k, v in state["ema"].items() if k.startswith("module.")])
    assert [float(flat.sum()), float(flat.abs().sum())] == pytest.approx(ref_ema, rel=1e-5)
    assert state["step"] == STEPS and "optimizer" not in state
    n_params = sum(k.startswith("model.") for k in state["loss"])
    assert n_params == len(state["ema"]) - 1  # every weight has its EMA (plus n_averaged)
    from nowwam.viz.report import count_checkpoint_parameters  # the run report reads DCP's metadata only

    assert count_checkpoint_parameters(crashed_then_resumed[0] / "checkpoints" / "step_00000012.dcp") == sum(
        v.numel() for k, v in state["loss"].items() if k.startswith("model."))


@pytest.mark.slow
def test_a_kill_during_a_sharded_save_and_a_corrupt_newest_checkpoint_then_an_exact_resume(crashed_then_resumed):
    out, names_after_crash, before_crash, resumed = crashed_then_resumed
    # the killed save left only its hidden temp folder; "latest" was still the complete step 6
    assert names_after_crash[-2:] == ["step_00000003.dcp", "step_00000006.dcp"], names_after_crash
    assert names_after_crash[0].startswith(".step_00000009.dcp.") and names_after_crash[0].endswith(".tmp")
    assert "temp file(s) left by an interrupted checkpoint write" in resumed.stderr
    # step 6 had a flipped byte: skipped by its checksum, renamed aside, the run resumed from step 3
    assert "skipping unreadable checkpoint" in resumed.stderr and "CRC-32" in resumed.stderr
    after = _losses(resumed.stdout)
    assert sorted(after) == list(range(4, STEPS + 1))
    for step in range(4, 9):  # computed before the crash and again after the resume from step 3: identical
        assert after[step] == before_crash[step], step
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert names == ["step_00000006.dcp.corrupt", "step_00000009.dcp", "step_00000012.dcp"], names


@pytest.mark.slow
def test_a_two_process_sharded_checkpoint_resumes_on_one_process(crashed_then_resumed, tmp_path):
    out, _, _, resumed = crashed_then_resumed
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "checkpoints" / "step_00000012.dcp")  # resume from step 9, written by 2 ranks
    one = _torchrun(HERE / "toy_run.py", str(copy), str(STEPS), str(EVERY), nproc=1,
                    TOY_OVERRIDES="train.parallel=fsdp", TOY_EMA="1")
    assert one.returncode == 0, one.stderr[-4000:]
    redo, first = _losses(one.stdout), _losses(resumed.stdout)
    assert sorted(redo) == [10, 11, 12]
    for step in redo:  # DCP reshards on load; one rank builds the whole batch
        assert redo[step] == pytest.approx(first[step], rel=1e-6, abs=1e-7), step
    assert _ema(one.stdout) == pytest.approx(_ema(resumed.stdout), rel=1e-6)


# -- fast checks, one process ---------------------------------------------------------------------
def _sharded_folder(tmp_path: Path) -> Path:
    """A real DCP checkpoint folder written by one process (no process group), with a manifest."""
    from nowwam.training.checkpoint_sharded import save_sharded

    model = torch.nn.Linear(3, 2)
    return save_sharded({"model": model.state_dict()}, {"step": 1, "config": {}}, tmp_path / "checkpoints", 1)


def test_an_unfinished_or_altered_sharded_checkpoint_is_named(tmp_path):
    folder = _sharded_folder(tmp_path)
    assert check_sharded_checkpoint(folder)["step"] == 1
    (folder / "manifest.json").unlink()  # as a save killed before its last file
    with pytest.raises(CheckpointError, match="manifest.json"):
        check_sharded_checkpoint(folder)
    with pytest.warns(RuntimeWarning, match="step_00000001.dcp"):
        assert latest_valid_checkpoint(tmp_path / "checkpoints") is None
    assert (tmp_path / "checkpoints" / "step_00000001.dcp.corrupt").is_dir()


def test_dcp_metadata_naming_other_code_is_refused_without_running_it(tmp_path):
    folder = _sharded_folder(tmp_path)
    assert type(read_dcp_metadata(folder)).__name__ == "Metadata"
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (folder / ".metadata").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(CheckpointError, match="not a DCP metadata class"):
        read_dcp_metadata(folder)
    assert not marker.exists()


def _rewrite(folder: Path, name: str, data: bytes) -> None:
    """Replace one file of a sharded checkpoint and update its manifest entry, so only the content is wrong."""
    from nowwam.training.checkpoint_sharded import _crc32

    (folder / name).write_bytes(data)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"][name] = {"size": len(data), "crc32": _crc32(folder / name)}
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_a_forged_dcp_relative_path_outside_the_folder_is_refused(tmp_path):
    folder = _sharded_folder(tmp_path)
    metadata = read_dcp_metadata(folder)
    shard = next(iter(metadata.storage_data.values())).relative_path
    shutil.copy(folder / shard, tmp_path / "outside.distcp")  # a readable file outside the checkpoint
    for info in metadata.storage_data.values():
        info.relative_path = "../../outside.distcp"
    _rewrite(folder, ".metadata", pickle.dumps(metadata))
    with pytest.raises(CheckpointError, match="outside.distcp"):
        read_dcp_metadata(folder)
    with pytest.raises(CheckpointError, match="outside"):
        load_checkpoint(folder)
    with pytest.warns(RuntimeWarning, match="step_00000001.dcp"):
        assert latest_valid_checkpoint(tmp_path / "checkpoints") is None


@pytest.mark.parametrize("payload", [{"not": "metadata"}, [1, 2], 3])
def test_a_wrong_type_dcp_metadata_falls_back_to_the_previous_checkpoint(tmp_path, payload):
    from nowwam.training.checkpoint_sharded import save_sharded

    older = _sharded_folder(tmp_path)
    newer = save_sharded({"model": torch.nn.Linear(3, 2).state_dict()}, {"step": 2, "config": {}},
                         tmp_path / "checkpoints", 2)
    _rewrite(newer, ".metadata", pickle.dumps(payload))
    with pytest.raises(CheckpointError, match="not DCP metadata"):
        check_sharded_checkpoint(newer)
    with pytest.warns(RuntimeWarning, match="step_00000002.dcp"):
        path, state = latest_valid_checkpoint(tmp_path / "checkpoints")
    assert path == older and state["step"] == 1
    assert (tmp_path / "checkpoints" / "step_00000002.dcp.corrupt").is_dir()


@pytest.mark.parametrize("manifest", [{"files": ["a"]}, {"files": {".metadata": 5}}, {"files": {".metadata": {}}},
                                      {"files": {"../x": {"size": 1, "crc32": 0}}}, [], {"files": {".metadata": {
                                          "size": "12", "crc32": None}}}])
def test_a_badly_structured_manifest_falls_back_to_the_previous_checkpoint(tmp_path, manifest):
    from nowwam.training.checkpoint_sharded import save_sharded

    older = _sharded_folder(tmp_path)
    newer = save_sharded({"model": torch.nn.Linear(3, 2).state_dict()}, {"step": 2, "config": {}},
                         tmp_path / "checkpoints", 2)
    (newer / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="manifest"):
        check_sharded_checkpoint(newer)
    with pytest.warns(RuntimeWarning, match="step_00000002.dcp"):
        path, _ = latest_valid_checkpoint(tmp_path / "checkpoints")
    assert path == older


def test_stale_sharded_temp_folders_are_removed(tmp_path):
    stale = tmp_path / ".step_00000004.dcp.x1y2.tmp"
    stale.mkdir()
    (stale / "__0_0.distcp").write_bytes(b"half")
    with pytest.warns(RuntimeWarning, match="interrupted checkpoint write"):
        assert clean_stale_temp_files(tmp_path) == [stale]
    assert not stale.exists()


def test_a_ddp_trainer_refuses_a_sharded_run_folder_naming_the_field(tmp_path):
    from nowwam.training.checkpoint_sharded import save_sharded
    from nowwam.training.trainer import ResumeConfigError

    trainer = make_trainer(str(tmp_path), 2)
    stored = apply_overrides(ExperimentConfig.from_dict(trainer.cfg.to_dict()), ["train.parallel=fsdp"])
    save_sharded({"model": {"w": torch.zeros(2)}}, {"step": 2, "config": stored.to_dict(), "scheduler": {},
                                                    "rng": {}}, tmp_path / "checkpoints", 2)
    with pytest.raises(ResumeConfigError, match="train.parallel: 'fsdp' -> 'ddp'"):
        trainer.maybe_resume()


def test_parallel_is_checked_and_a_change_refuses_to_resume(tmp_path):
    cfg = ExperimentConfig()
    with pytest.raises(ValueError, match="train.parallel='zero'.*'ddp', 'fsdp'"):
        apply_overrides(cfg, ["train.parallel=zero"])
    fsdp = apply_overrides(ExperimentConfig(), ["train.parallel=fsdp"])
    fatal, _ = resume_conflicts(cfg.to_dict(), fsdp.to_dict())
    assert fatal == ["train.parallel: 'ddp' -> 'fsdp'"]
    with pytest.raises(ValueError, match="needs a process group: launch with torchrun"):
        env = {k: os.environ.pop(k) for k in ("MASTER_ADDR", "RANK", "WORLD_SIZE") if k in os.environ}
        try:
            make_trainer(str(tmp_path), 2, overrides=("train.parallel=fsdp",))
        finally:
            os.environ.update(env)
