"""One training per run folder: a second process is refused by name, a dead holder's lock is taken over.

After a SIGKILL of the ``torchrun`` launcher its workers can outlive it and go
on writing checkpoints; a resume started meanwhile in the same folder must
refuse instead of mixing the two runs' files.
"""
import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from nowwam.folder_lock import FolderBusyError
from nowwam.training import ResumeConfigError
from tests.training.toy_run import make_trainer

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}

HOLD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from nowwam.folder_lock import FolderLock
    lock = FolderLock(Path(sys.argv[1]) / ".lock", "run folder").acquire()
    print("held", flush=True)
    time.sleep(300)
""")


@pytest.fixture
def holder(tmp_path):
    """Another live process holding the run folder's lock (as an orphaned worker of a killed launcher would)."""
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE, text=True, env=ENV,
                            cwd=ROOT)
    assert proc.stdout.readline().strip() == "held"
    yield run, proc
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=30)


def test_a_second_process_in_a_running_folder_is_refused_naming_the_holder(holder):
    run, proc = holder
    trainer = make_trainer(str(run), steps=2, ckpt_every=2)
    with pytest.raises(FolderBusyError, match=rf"run folder .*run is in use by pid {proc.pid}"):
        trainer.train()
    assert trainer.step == 0 and not (run / "checkpoints").exists()  # nothing written


def test_the_lock_of_a_killed_run_is_taken_over_and_released_at_the_end(holder):
    run, proc = holder
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    trainer = make_trainer(str(run), steps=2, ckpt_every=2)
    assert [m["step"] for m in trainer.train()] == [1, 2]
    make_trainer(str(run), steps=3, ckpt_every=3).train()  # the first run released it when it finished


def test_a_lock_file_alone_is_not_a_used_folder_and_move_aside_keeps_the_lock(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").write_text("{}")  # left by a run that stopped before its first checkpoint
    make_trainer(str(run), steps=2, ckpt_every=2, overrides=("train.resume=false",)).train()
    moving = make_trainer(str(run), steps=1, ckpt_every=1,
                          overrides=("train.resume=false", "train.used_out_dir=move_aside"))
    with pytest.warns(RuntimeWarning, match="moved the previous run"):
        moving.start()
    (old,) = tmp_path.glob("run.old-*")
    assert (old / "checkpoints" / "step_00000002.pt").exists()
    assert (run / ".lock").exists()
    probe = subprocess.run([sys.executable, "-c", HOLD, str(run)], capture_output=True, text=True, env=ENV, cwd=ROOT,
                           timeout=60)
    assert probe.returncode != 0 and f"in use by pid {os.getpid()}" in probe.stderr  # still held in its place
    moving.train()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_under_torchrun_every_rank_is_refused_without_a_hang(holder):
    run, proc = holder
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={_free_port()}",
           str(HERE / "toy_run.py"), str(run), "2", "2"]
    done = subprocess.run(cmd, capture_output=True, text=True, env={**ENV, "TOY_START": "1"}, cwd=ROOT, timeout=120)
    assert done.returncode != 0
    assert done.stderr.count(f"in use by pid {proc.pid}") >= 2, done.stderr[-3000:]  # both ranks name the holder
    assert not (run / "checkpoints").exists()


def test_under_torchrun_start_then_train_takes_the_lock_once_and_releases_it(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={_free_port()}",
           str(HERE / "toy_run.py"), str(run), "2", "2"]
    done = subprocess.run(cmd, capture_output=True, text=True, env={**ENV, "TOY_START": "1", "TOY_TRAIN": "1"},
                          cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (run / "checkpoints" / "step_00000002.pt").exists()
    make_trainer(str(run), steps=3, ckpt_every=3).train()  # released: this process takes it


def test_a_start_that_fails_releases_the_folder(tmp_path):
    make_trainer(str(tmp_path), steps=2, ckpt_every=2).train()
    other = make_trainer(str(tmp_path), steps=2, ckpt_every=2, overrides=("model.expert_width=16",))
    with pytest.raises(ResumeConfigError):
        other.start()
    make_trainer(str(tmp_path), steps=3, ckpt_every=3).train()  # not left locked by the refused run


def test_preparing_a_folder_another_run_holds_is_refused_and_its_temp_files_survive(holder):
    from nowwam.training.run_dir import prepare_run_dir

    run, proc = holder
    in_flight = run / "checkpoints" / ".step_00000002.pt.x1y2.tmp"  # the live run's checkpoint being written
    in_flight.parent.mkdir(parents=True)
    in_flight.write_bytes(b"half")
    with pytest.raises(FolderBusyError, match=f"in use by pid {proc.pid}"):
        prepare_run_dir(run, resume=True)  # as the tutorial does before it builds its trainer
    assert in_flight.exists()
