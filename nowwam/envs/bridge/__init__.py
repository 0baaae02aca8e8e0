"""A generic bridge to a simulator running in another Python interpreter.

Used by the RoboCasa env (whose numpy / MuJoCo / robosuite pins cannot share a
virtual environment with LIBERO's), but knows nothing about RoboCasa: any
server object importable by the other interpreter can be driven through it.
See :class:`BridgeProcess`.
"""
from nowwam.envs.bridge._wire import ProtocolError
from nowwam.envs.bridge.process import (
    WORKER_SCRIPT,
    BridgeError,
    BridgeProcess,
    InterpreterError,
    WorkerCallError,
    WorkerCrashed,
    WorkerTimeout,
)

__all__ = [
    "WORKER_SCRIPT",
    "BridgeError",
    "BridgeProcess",
    "InterpreterError",
    "ProtocolError",
    "WorkerCallError",
    "WorkerCrashed",
    "WorkerTimeout",
]
