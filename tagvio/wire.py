"""Encode and decode tagvio messages: msgpack maps validated against ``tagvio.schema``.

``encode`` and ``decode`` are pure. A message that fails to decode or validate raises
WireError with a ``kind`` (``msgpack``, ``schema``, ``invalid``) so services can count
each kind of bad input; it never yields a partial message.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

import msgpack
import msgspec
import numpy as np
from numpy.typing import NDArray

from tagvio.errors import WireError
from tagvio.schema import FAST, MESSAGES, schema_family

__all__ = ["decode", "encode", "encode_parts", "header", "now_ns", "pack_array", "unpack_array", "validate"]

_MAX_BYTES = 64 * 1024 * 1024
_CHANNELS = {"mono8": 1, "bgr8": 3}


def now_ns() -> int:
    """Wall-clock time in integer nanoseconds since the UNIX epoch (stamps on the wire)."""
    return time.time_ns()


def header(schema: str, *, stamp_ns: int, seq: int, source: str) -> dict[str, Any]:
    """The four fields every message starts with."""
    if schema not in MESSAGES:
        raise WireError(f"unknown schema {schema!r}", kind="schema")
    return {"schema": schema, "stamp_ns": int(stamp_ns), "seq": int(seq), "source": source}


def pack_array(a: NDArray[Any]) -> dict[str, Any]:
    """An ndarray as ``{"dtype", "shape", "data": bin}`` (C order, little-endian dtype string)."""
    arr = np.ascontiguousarray(a)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def unpack_array(d: dict[str, Any]) -> NDArray[Any]:
    """Inverse of :func:`pack_array`, zero-copy over the bytes (read-only view)."""
    try:
        dtype = np.dtype(d["dtype"])
        shape = tuple(int(s) for s in d["shape"])
        data = d["data"]
        if dtype.hasobject:
            raise WireError("object arrays are not allowed on the wire", kind="invalid")
        count = int(np.prod(shape)) if shape else 1
        if count * dtype.itemsize != len(data):
            raise WireError(
                f"array of shape {shape} {dtype} needs {count * dtype.itemsize} bytes, has {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype, count=count).reshape(shape)
    except (KeyError, TypeError, ValueError) as err:
        raise WireError(f"bad array: {err}", kind="invalid") from err


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, memoryview):
        return obj.tobytes()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: dict[str, Any], *, check: bool = True) -> bytes:
    """Msgpack bytes of a message; with ``check`` the message is validated first.

    numpy arrays and scalars become lists and numbers. A message that would not decode
    on the other side raises WireError here instead.
    """
    try:
        # msgspec's untyped msgpack encoder: the same bytes as msgpack.packb(msg, use_bin_type=True)
        # (maps in insertion order, the smallest int encoding, float64, str as str and bytes as bin;
        # tests/core/test_wire.py compares them) in about a fifth of the time. The module function
        # (its state per call), not a shared Encoder: an Encoder keeps its output buffer on itself
        # (msgspec's _core.c), and the enc_hook (numpy) runs Python, where another thread may
        # encode meanwhile. Measured the same speed (57 us for a 53-tag Detections).
        packed = msgspec.msgpack.encode(msg, enc_hook=_default)
    except (TypeError, OverflowError) as err:  # what msgpack.packb raises for the same input
        raise TypeError(f"cannot encode message: {err}") from err
    if check:
        validate(msgpack.unpackb(packed, raw=False))
    return packed


def _bin_header(n: int) -> bytes:
    """Msgpack's header of an n-byte bin, in its smallest form (as msgspec and msgpack write it)."""
    if n < 1 << 8:
        return b"\xc4" + n.to_bytes(1, "big")
    if n < 1 << 16:
        return b"\xc5" + n.to_bytes(2, "big")
    return b"\xc6" + n.to_bytes(4, "big")


def encode_parts(msg: dict[str, Any]) -> tuple[bytes, bytes | bytearray]:
    """(head, tail) with ``head + tail == encode(msg, check=False)``, the tail not copied.

    tail is the message's last field's binary value itself (b"" when that field is not
    binary). A Frame's pixels are its last field: a publisher writes head and tail straight into a
    shared-memory buffer, one copy of the pixels instead of encode's copy and then that one.
    """
    last = next(reversed(msg)) if msg else None
    tail = msg[last] if last is not None else None
    if not isinstance(tail, bytes | bytearray):
        return encode(msg, check=False), b""
    try:
        # the same map with an empty bin last: its header (0xc4 0x00) ends the bytes
        head = msgspec.msgpack.encode({**msg, last: b""}, enc_hook=_default)
    except (TypeError, OverflowError) as err:
        raise TypeError(f"cannot encode message: {err}") from err
    return head[:-2] + _bin_header(len(tail)), tail


def validate(msg: Any, expect: str | Iterable[str] | None = None) -> dict[str, Any]:
    """Check a decoded message against its schema (and the expected type); return it."""
    if type(msg) is not dict:
        raise WireError(f"a message must be a map, got {type(msg).__name__}", kind="invalid")
    name = msg.get("schema")
    if type(name) is not str:
        raise WireError("message without a 'schema' string", kind="schema")
    spec = MESSAGES.get(name)
    if spec is None:
        fam = schema_family(name)
        known = [m for m in MESSAGES if schema_family(m) == fam]
        hint = f"; this build reads {known[0]}" if known else ""
        raise WireError(f"unknown schema {name!r}{hint}", kind="schema")
    if expect is not None:
        wanted = (expect,) if isinstance(expect, str) else tuple(expect)
        if name not in wanted:
            raise WireError(f"expected {' or '.join(wanted)}, got {name}", kind="schema")
    if not FAST[name](msg):
        spec.check(msg, name)  # the reference check names the bad field
    if name == "tagvio.Frame/1" and msg["encoding"] in _CHANNELS:
        need = msg["width"] * msg["height"] * _CHANNELS[msg["encoding"]]
        if len(msg["data"]) != need:
            raise WireError(
                f"{name}.data: {msg['encoding']} {msg['width']}x{msg['height']} needs {need} bytes, "
                f"has {len(msg['data'])}",
                kind="invalid",
            )
    return msg


def decode(data: bytes | bytearray | memoryview, expect: str | Iterable[str] | None = None) -> dict[str, Any]:
    """Decode and validate msgpack bytes; WireError on anything malformed."""
    if len(data) > _MAX_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {_MAX_BYTES}", kind="msgpack")
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.UnpackException, ValueError, TypeError, UnicodeDecodeError) as err:
        raise WireError(f"not a msgpack message: {err}", kind="msgpack") from err
    except Exception as err:  # msgpack raises assorted errors on hostile input (ExtraData, recursion)
        raise WireError(f"not a msgpack message: {type(err).__name__}: {err}", kind="msgpack") from err
    return validate(msg, expect)
