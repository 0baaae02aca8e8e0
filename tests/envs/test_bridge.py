"""The simulator bridge on its own, with a trivial numpy-only worker (no simulator needed)."""
from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from nowwam.envs.bridge import (
    BridgeError,
    BridgeProcess,
    InterpreterError,
    ProtocolError,
    WorkerCallError,
    WorkerCrashed,
    WorkerTimeout,
)
from nowwam.envs.bridge import _wire
from nowwam.envs.bridge._wire import encode_message, read_message

TOY = f"{Path(__file__).parent / 'bridge_targets' / 'toy_server.py'}:Toy"


def _gone(pid: int, wait: float = 10.0) -> bool:
    end = time.monotonic() + wait
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # a zombie counts as gone: it has exited and waits for its parent
        try:
            if Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
                return True
        except OSError:
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def toy():
    worker = BridgeProcess(sys.executable, TOY, {"scale": 2.0}, timeout=20)
    yield worker
    worker.close()


def test_arrays_and_values_round_trip(toy):
    out = toy.call("step", action=np.arange(4, dtype=np.float64))
    assert out["obs"].dtype == np.float32 and out["obs"].tolist() == [0, 2, 4, 6]
    assert out["steps"] == 1 and out["image"].shape == (2, 3, 3) and out["image"].dtype == np.uint8
    assert toy.call("step", action=np.ones(1))["steps"] == 2  # the same server object answers
    assert toy.info["kind"] == "toy" and toy.info["numpy"] == np.__version__
    # its print went to stderr, not into the stream; stderr is read by a thread, so give it a moment on a busy machine
    deadline = time.monotonic() + 10
    while "must not corrupt" not in toy.stderr_tail() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "must not corrupt" in toy.stderr_tail()


def test_remote_exception_keeps_the_worker(toy):
    with pytest.raises(WorkerCallError, match="bad action for the toy") as info:
        toy.call("raise_error")
    assert info.value.remote_type == "ValueError" and "raise_error" in info.value.remote_traceback
    with pytest.raises(WorkerCallError, match="no public method"):
        toy.call("_private")
    with pytest.raises(WorkerCallError, match="cannot cross the bridge"):
        toy.call("unpicklable")
    assert toy.call("step", action=np.zeros(2))["steps"] == 1 and toy.alive


def test_crash_names_exit_code_and_stderr(toy):
    with pytest.raises(WorkerCrashed, match="exit code 3") as info:
        toy.call("crash")
    assert "about to crash" in str(info.value)
    assert not toy.alive
    with pytest.raises(Exception, match="closed"):
        toy.call("step", action=np.zeros(1))


def test_hang_times_out_and_kills(toy):
    pid = toy.call("pid")["value"]
    start = time.monotonic()
    with pytest.raises(WorkerTimeout, match="within 1 s"):
        toy.call("hang", timeout=1.0)
    assert time.monotonic() - start < 10
    assert _gone(pid)


def test_missing_interpreter():
    with pytest.raises(InterpreterError, match="cannot start the worker interpreter"):
        BridgeProcess("/nonexistent/bin/python", TOY)


def test_interpreter_without_numpy(tmp_path):
    # a real interpreter that lacks numpy: a bare venv of the base Python
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(tmp_path / "bare")], check=True)
    bare = tmp_path / "bare" / "bin" / "python"
    with pytest.raises(InterpreterError, match="No module named 'numpy'"):
        BridgeProcess(bare, TOY, start_timeout=60)


def test_factory_failure_is_an_interpreter_error():
    with pytest.raises(InterpreterError, match="a module the simulator needs is missing"):
        BridgeProcess(sys.executable, TOY, {"fail_init": True})
    with pytest.raises(InterpreterError, match="No such file|cannot load"):
        BridgeProcess(sys.executable, "/nonexistent/server.py:Toy")


def test_close_and_garbage_collection_stop_the_worker():
    worker = BridgeProcess(sys.executable, TOY)
    pid = worker.pid
    worker.close()
    worker.close()  # idempotent
    assert _gone(pid)
    worker = BridgeProcess(sys.executable, TOY)
    pid = worker.pid
    del worker
    gc.collect()
    assert _gone(pid)


def test_worker_stopped_at_interpreter_exit(tmp_path):
    # a user script that never closes its bridge: the worker must not outlive it
    script = tmp_path / "user.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        from nowwam.envs.bridge import BridgeProcess
        worker = BridgeProcess(sys.executable, {TOY!r})
        print(worker.pid, flush=True)
    """))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=120, check=True)
    assert _gone(int(out.stdout.split()[-1]))


def test_wire_refuses_pickles_and_garbage():
    with pytest.raises(TypeError, match="dtype object"):
        encode_message({}, {"x": np.array([None], dtype=object)})
    # a hand-made .npy holding a pickled object array is refused on read
    import io

    stream = io.BytesIO()
    np.save(stream, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    payload = stream.getvalue()
    header = b'{"arrays":["x"]}'
    raw = len(header).to_bytes(8, "little") + header + len(payload).to_bytes(8, "little") + payload
    with pytest.raises(ProtocolError, match="pickle-free"):
        read_message(io.BytesIO(raw).read)
    with pytest.raises(ProtocolError, match="corrupted"):
        read_message(io.BytesIO(b"hello world, not a message" * 4).read)


def test_timeout_covers_a_large_call_to_a_stopped_worker(toy):
    # a call larger than the pipe buffer (64 KiB) blocks in write() while the worker does not read
    pid = toy.call("pid")["value"]
    os.kill(pid, signal.SIGSTOP)
    start = time.monotonic()
    try:
        with pytest.raises(WorkerTimeout, match="within 1 s"):
            toy.call("step", action=np.zeros(1_000_000), timeout=1.0)
    finally:
        try:  # never leave a stopped process behind, whatever the bridge did
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    assert time.monotonic() - start < 10
    assert _gone(pid) and not toy.alive


def test_memory_error_mid_reply_does_not_desynchronise(toy, monkeypatch):
    # an allocation that fails while a reply is read leaves the rest of that reply in the pipe:
    # the bridge must not read it as the answer to the next call
    real = _wire._read_exact

    def failing(read, n):
        if n > 100_000:
            raise MemoryError(f"cannot allocate {n} bytes")
        return real(read, n)

    pid = toy.pid
    monkeypatch.setattr(_wire, "_read_exact", failing)
    with pytest.raises(MemoryError):
        toy.call("big", n=200_000)
    monkeypatch.setattr(_wire, "_read_exact", real)
    assert not toy.alive and _gone(pid)
    with pytest.raises(BridgeError, match="closed.*MemoryError"):
        toy.call("step", action=np.zeros(1))


def test_only_listed_methods_are_served(toy):
    # public and callable, but not in BRIDGE_METHODS
    with pytest.raises(WorkerCallError, match="does not serve 'helper'"):
        toy.call("helper")
    with pytest.raises(WorkerCallError, match="does not serve 'info'"):
        toy.call("info")
    # a private name is refused even when the server lists it
    with pytest.raises(WorkerCallError, match="no public method '_private'"):
        toy.call("_private")
    assert "step" in toy.info["methods"] and "helper" not in toy.info["methods"]


def test_server_without_a_method_list_is_refused():
    with pytest.raises(InterpreterError, match="BRIDGE_METHODS"):
        BridgeProcess(sys.executable, TOY.replace(":Toy", ":Bare"))
