"""The worker side of the simulator bridge, run BY PATH with the simulator's interpreter.

    <simulator python> /path/to/nowwam/envs/bridge/worker.py <target>

``<target>`` is ``path/to/file.py:factory`` or ``module:factory``: a callable
that takes the JSON keyword arguments of the parent's ``init`` message and
returns the *server*, an object that names the methods it serves in a
``BRIDGE_METHODS`` tuple of strings; they take and return JSON values and
numpy arrays. The worker then answers ``call`` messages
(``server.<method>(**kwargs)``, for a listed, public method only) until
``close`` or the end of its input. A server without the list is refused at
start: whatever else is reachable on it (helpers, attributes that happen to
be callable) is not part of what it offers.

Needs only the standard library, numpy and whatever the target imports: this
file never imports torch or nowwam (the framing module ``_wire.py`` next to it
is found because Python puts a script's folder first on ``sys.path``).

The real stdout is kept for messages and file descriptor 1 is pointed at
stderr, so a simulator that prints cannot corrupt the stream.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import traceback


def _protect_streams():
    # messages go through private copies of fds 0/1; prints of the simulator land on stderr
    proto_in = os.fdopen(os.dup(0), "rb", buffering=0)
    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    sys.stdout = sys.stderr
    return proto_in, proto_out


def _load_target(target: str):
    location, sep, name = target.rpartition(":")
    if not sep or not location or not name:
        raise ValueError(f"target must be 'file.py:factory' or 'module:factory', got {target!r}")
    if location.endswith(".py"):
        spec = importlib.util.spec_from_file_location(f"_bridge_target_{os.getpid()}", location)
        if spec is None or spec.loader is None:
            raise FileNotFoundError(f"cannot load target file {location}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
    else:
        module = importlib.import_module(location)
    return getattr(module, name)


def _split(result):
    # JSON values one way, numpy arrays the other
    import numpy as np

    if result is None:
        return {}, {}
    if not isinstance(result, dict):
        result = {"value": result}
    values, arrays = {}, {}
    for key, value in result.items():
        if isinstance(value, np.ndarray):
            arrays[str(key)] = value
        elif isinstance(value, np.generic):
            values[str(key)] = value.item()
        else:
            values[str(key)] = value
    return values, arrays


def _served_methods(server) -> tuple:
    names = getattr(server, "BRIDGE_METHODS", None)
    if not isinstance(names, (tuple, list)) or not all(isinstance(n, str) for n in names):
        raise TypeError(f"{type(server).__name__} must list the methods it serves in BRIDGE_METHODS "
                        f"(a tuple of method names), got {names!r}")
    missing = [n for n in names if not n.startswith("_") and not callable(getattr(server, n, None))]
    if missing:
        raise AttributeError(f"{type(server).__name__}.BRIDGE_METHODS names {missing}, which it does not have")
    return tuple(n for n in names if not n.startswith("_"))


def _error(err: BaseException) -> dict:
    return {"ok": False, "error": type(err).__name__, "message": str(err),
            "traceback": "".join(traceback.format_exception(type(err), err, err.__traceback__))}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: worker.py <file.py:factory | module:factory>", file=sys.stderr)
        return 2
    proto_in, proto_out = _protect_streams()
    import numpy as np  # noqa: F401 - a missing numpy must fail here, visibly, before the handshake

    from _wire import encode_message, read_message, write_message

    header, arrays = read_message(proto_in.read)
    if header.get("op") != "init":
        write_message(proto_out, {"ok": False, "error": "ProtocolError", "message": f"expected init, got {header.get('op')!r}"})
        return 2
    try:
        server = _load_target(argv[0])(**header.get("kwargs", {}), **arrays)
        served = _served_methods(server)
        info = getattr(server, "info", lambda: {})()
    except BaseException as err:  # noqa: BLE001 - reported to the parent with its traceback
        write_message(proto_out, _error(err))
        return 1
    write_message(proto_out, {"ok": True, "info": {"python": sys.version.split()[0], "executable": sys.executable,
                                                  "numpy": np.__version__, "pid": os.getpid(), **dict(info or {}),
                                                  "methods": list(served)}})
    while True:
        try:
            header, arrays = read_message(proto_in.read)
        except EOFError:  # the parent went away: nothing left to serve
            break
        except BaseException as err:  # noqa: BLE001 - MemoryError, a corrupted stream...
            # part of the message is still unread: nothing after it can be parsed, so say why and stop
            print(f"bridge worker: cannot read a message ({type(err).__name__}: {err}); exiting", file=sys.stderr)
            return 1
        op = header.get("op")
        if op == "close":
            try:
                getattr(server, "close", lambda: None)()
            finally:
                write_message(proto_out, {"ok": True})
            break
        if op != "call":
            write_message(proto_out, {"ok": False, "error": "ProtocolError", "message": f"unknown op {op!r}"})
            continue
        method = str(header.get("method", ""))
        try:
            if method.startswith("_"):
                raise AttributeError(f"{type(server).__name__} has no public method {method!r}")
            if method not in served:
                raise AttributeError(f"{type(server).__name__} does not serve {method!r} "
                                     f"(its BRIDGE_METHODS: {', '.join(served)})")
            values, out = _split(getattr(server, method)(**header.get("kwargs", {}), **arrays))
            reply = {"ok": True, "values": values}
        except BaseException as err:  # noqa: BLE001 - one failed call does not end the worker
            reply, out = _error(err), {}
        try:
            message = encode_message(reply, out)
        except (TypeError, ValueError) as err:  # a result that is neither JSON nor a plain array
            message = encode_message(_error(TypeError(f"{method} returned a value that cannot cross the bridge: {err}")))
        except MemoryError as err:  # nothing was written yet: the stream is whole, the result is dropped
            del out
            message = encode_message(_error(MemoryError(f"{method}'s result could not be encoded: {err}")))
        proto_out.write(message)
        proto_out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
