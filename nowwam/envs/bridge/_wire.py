"""Message framing of the simulator bridge: a JSON header and numpy arrays, no pickle.

This file is imported by BOTH sides: by :mod:`nowwam.envs.bridge.process` in
the user's interpreter and, by path, by ``worker.py`` in the simulator's
interpreter. It must therefore depend on the standard library and numpy only
(no torch, no other nowwam module).

A message is::

    8-byte little-endian length of the header | UTF-8 JSON header |
    for each array named in header["arrays"]: 8-byte length | .npy bytes

Arrays are written with :func:`numpy.save` and read with
``numpy.load(..., allow_pickle=False)``, so object arrays are refused on both
sides and nothing received is ever unpickled.

Examples:
    >>> import io, numpy as np
    >>> buffer = io.BytesIO()
    >>> write_message(buffer, {"op": "step"}, {"action": np.arange(3.0)})
    >>> _ = buffer.seek(0)
    >>> header, arrays = read_message(buffer.read)
    >>> header["op"], arrays["action"].tolist()
    ('step', [0.0, 1.0, 2.0])
"""
from __future__ import annotations

import io
import json
import struct

import numpy as np

__all__ = ["ProtocolError", "MAX_HEADER_BYTES", "encode_message", "read_message", "write_message"]

#: A header larger than this is a corrupted stream, not a message.
MAX_HEADER_BYTES = 64 * 1024 * 1024
_LEN = struct.Struct("<Q")


class ProtocolError(RuntimeError):
    """The byte stream is not a bridge message (corrupted, truncated, or something printed into it)."""


def encode_message(header: dict, arrays: dict | None = None) -> bytes:
    """The bytes of one message; ``header["arrays"]`` is set to the array names."""
    arrays = dict(arrays or {})
    header = dict(header)
    header["arrays"] = list(arrays)
    parts = []
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    parts += [_LEN.pack(len(raw)), raw]
    for name, value in arrays.items():
        value = np.asarray(value)
        if value.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; only numeric/bool/str arrays cross the bridge")
        stream = io.BytesIO()
        np.save(stream, value, allow_pickle=False)
        data = stream.getvalue()
        parts += [_LEN.pack(len(data)), data]
    return b"".join(parts)


def write_message(stream, header: dict, arrays: dict | None = None) -> None:
    """Write one message to a binary file-like ``stream`` and flush it."""
    stream.write(encode_message(header, arrays))
    stream.flush()


def _read_exact(read, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = read(n - got)
        if not chunk:
            raise EOFError(f"stream closed after {got} of {n} bytes")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def read_message(read) -> tuple[dict, dict]:
    """Read one message with ``read(n) -> bytes`` (which may return fewer bytes).

    Raises:
        EOFError: the stream ended (the other side exited).
        ProtocolError: the bytes are not a message.
    """
    (size,) = _LEN.unpack(_read_exact(read, _LEN.size))
    if size > MAX_HEADER_BYTES:
        raise ProtocolError(f"header of {size} bytes announced; the stream is corrupted (did something print into it?)")
    try:
        header = json.loads(_read_exact(read, size).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProtocolError(f"header is not JSON ({err}); the stream is corrupted") from None
    if not isinstance(header, dict) or not isinstance(header.get("arrays", []), list):
        raise ProtocolError(f"header must be a JSON object with an 'arrays' list, got {str(header)[:200]}")
    arrays = {}
    for name in header.pop("arrays", []):
        (length,) = _LEN.unpack(_read_exact(read, _LEN.size))
        try:
            arrays[str(name)] = np.load(io.BytesIO(_read_exact(read, length)), allow_pickle=False)
        except ValueError as err:
            raise ProtocolError(f"array {name!r} is not a pickle-free .npy payload ({err})") from None
    return header, arrays
