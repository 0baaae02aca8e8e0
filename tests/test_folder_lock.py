"""FolderLock: a second process is refused by name, a dead holder's lock is taken over, links are refused."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

from nowwam.folder_lock import FolderBusyError, FolderLock


def _hold(lock_file, seconds):
    code = textwrap.dedent(f"""
        import sys, time
        from nowwam.folder_lock import FolderLock
        lock = FolderLock({str(lock_file)!r}, "run folder").acquire()
        print("held", flush=True)
        time.sleep({seconds})
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_process_is_refused_with_the_holders_pid(tmp_path):
    proc = _hold(tmp_path / ".lock", 30)
    try:
        with pytest.raises(FolderBusyError, match=rf"in use by pid {proc.pid} on "):
            FolderLock(tmp_path / ".lock", "run folder").acquire()
    finally:
        proc.kill()
        proc.wait()


def test_the_lock_of_a_killed_process_is_taken_over(tmp_path, caplog):
    proc = _hold(tmp_path / ".lock", 30)
    proc.kill()
    proc.wait()
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == proc.pid  # the stale record is still there
    with caplog.at_level("INFO", logger="nowwam.folder_lock"):
        with FolderLock(tmp_path / ".lock", "run folder") as lock:
            assert lock.holder()["pid"] == os.getpid()
    assert f"from pid {proc.pid}, which died" in caplog.text


def test_a_symlink_at_the_lock_name_is_refused_not_truncated(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").symlink_to(victim)
    with pytest.raises(FolderBusyError, match="symlink"):
        FolderLock(run / ".lock").acquire()
    assert victim.read_text() == "precious"


def test_release_lets_the_next_holder_in(tmp_path):
    first = FolderLock(tmp_path / ".lock").acquire()
    first.release()
    with FolderLock(tmp_path / ".lock") as second:
        assert second.held


def test_a_fifo_at_the_lock_name_is_refused_without_hanging(tmp_path):
    # a FIFO planted at the name blocked the read of the holder's record for ever
    os.mkfifo(tmp_path / ".lock")
    code = textwrap.dedent(f"""
        from nowwam.folder_lock import FolderBusyError, FolderLock
        try:
            FolderLock({str(tmp_path / ".lock")!r}, "run folder").acquire()
        except FolderBusyError as err:
            print("refused:", err)
    """)
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("FolderLock hung on a FIFO at its name")
    assert "refused:" in out.stdout and "FIFO" in out.stdout and ".lock" in out.stdout, out.stdout + out.stderr
    assert FolderLock(tmp_path / ".lock").holder() is None  # reading the record does not block either


def test_the_lock_file_gets_the_mode_open_gives(tmp_path):
    old = os.umask(0o002)
    try:
        with FolderLock(tmp_path / ".lock"):
            pass
    finally:
        os.umask(old)
    assert os.stat(tmp_path / ".lock").st_mode & 0o777 == 0o664
