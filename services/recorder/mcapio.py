"""MCAP recording and reading of tagvio messages (pure: no Zenoh).

Layout of a recording: one MCAP channel per key (topic = the Zenoh key), message_encoding
``msgpack`` (the payload bytes exactly as they were on the wire), and per channel the
schema ``tagvio.X/1`` with encoding ``jsonschema`` and the JSON Schema of
``tagvio.schema.json_schema``. A payload that is not a tagvio message (no ``schema``
field) goes on a schemaless channel with message_encoding ``application/octet-stream``.
``log_time`` = when the recorder got the message (its clock), ``publish_time`` = the
message's ``stamp_ns`` (capture time).

Crash safety: chunks are small (``chunk_size``) and the writer flushes the open chunk and
the file every ``flush_s``, so a recorder killed with SIGKILL leaves every flushed chunk
readable: ``iter_recording`` reads such a file linearly (no footer or summary needed) and
stops at the torn tail.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import msgpack
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from tagvio.clock import Clock
from tagvio.schema import MESSAGES, json_schema

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
PROFILE = "tagvio"
LIBRARY = "tagvio-recorder"


# --- writing --------------------------------------------------------------------------------


def peek_header(payload: bytes) -> tuple[str | None, int]:
    """``(schema, stamp_ns)`` of a msgpack tagvio message, ``(None, 0)`` if it is not one."""
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except Exception:  # any undecodable payload is recorded as opaque bytes
        return None, 0
    if not isinstance(msg, dict):
        return None, 0
    schema = msg.get("schema")
    stamp = msg.get("stamp_ns")
    return (
        schema if isinstance(schema, str) else None,
        stamp if isinstance(stamp, int) and stamp >= 0 else 0,
    )


class McapRecorder:
    """Writes (key, payload) pairs into an MCAP file; bounded memory, periodic flushes.

    Memory: one open chunk (``chunk_size`` bytes) plus the chunk index (a few dozen bytes
    per chunk) and one entry per channel.
    """

    def __init__(
        self,
        out: str | Path | IO[bytes],
        *,
        clock: Clock,
        chunk_size: int = 256 * 1024,
        compression: Compression = "zstd",
        flush_s: float = 1.0,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self._own = isinstance(out, str | Path)
        self._f: IO[bytes] = open(out, "wb") if isinstance(out, str | Path) else out  # noqa: SIM115
        self.clock = clock
        self.flush_s = flush_s
        self._writer = Writer(self._f, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("tagvio", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str | None], int] = {}
        self._seq: dict[int, int] = {}
        self._last_flush = clock.monotonic()
        self.count = 0
        self.closed = False

    def _schema_id(self, name: str) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            body = json_schema(name) if name in MESSAGES else {"title": name}
            sid = self._writer.register_schema(name, "jsonschema", json.dumps(body).encode())
            self._schemas[name] = sid
        return sid

    def _channel_id(self, key: str, schema: str | None) -> int:
        cid = self._channels.get((key, schema))
        if cid is None:
            if schema is None:
                cid = self._writer.register_channel(key, "application/octet-stream", 0)
            else:
                cid = self._writer.register_channel(key, "msgpack", self._schema_id(schema))
            self._channels[(key, schema)] = cid
        return cid

    def write(
        self,
        key: str,
        payload: bytes,
        *,
        log_time_ns: int | None = None,
        schema: str | None = None,
        stamp_ns: int | None = None,
    ) -> None:
        """Record one message received on ``key`` (log time = now unless given).

        ``schema`` and ``stamp_ns`` spare decoding the payload when the caller knows them.
        """
        if schema is None or stamp_ns is None:
            schema, stamp = peek_header(payload)
        else:
            stamp = stamp_ns
        cid = self._channel_id(key, schema)
        seq = self._seq.get(cid, 0) + 1
        self._seq[cid] = seq
        t = self.clock.now_ns() if log_time_ns is None else log_time_ns
        self._writer.add_message(cid, log_time=t, data=payload, publish_time=stamp or t, sequence=seq)
        self.count += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Flush the open chunk and the file if ``flush_s`` passed since the last flush."""
        now = self.clock.monotonic()
        if now - self._last_flush >= self.flush_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Close the open chunk and flush it to the OS (readable after a crash from here on)."""
        self._writer.flush()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._f.flush()
        if self._own:
            self._f.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reading --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Record:
    """One recorded message."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    schema: str | None
    data: bytes

    def decode(self) -> dict[str, Any]:
        """The msgpack payload as a dict (not validated)."""
        msg = msgpack.unpackb(self.data, raw=False)
        if not isinstance(msg, dict):
            raise ValueError(f"{self.key}: payload is not a message map")
        return msg


def iter_recording(
    path: str | Path,
    key_filter: Callable[[str], bool] | None = None,
    *,
    truncated_ok: bool = True,
) -> Iterator[Record]:
    """Messages of a recording in file order (= arrival order), optionally filtered by key.

    ``key_filter``: keep a record when it returns True for its key (tagvio.bus.KeyFilter).

    Reads linearly, so a file without summary or footer (recorder killed) is fine: with
    ``truncated_ok`` the torn last chunk ends the iteration instead of raising.
    """
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        it = reader.iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError):
                if truncated_ok:
                    return
                raise
            if key_filter is not None and not key_filter(channel.topic):
                continue
            yield Record(
                key=channel.topic,
                log_time_ns=message.log_time,
                publish_time_ns=message.publish_time,
                schema=schema.name if schema is not None else None,
                data=message.data,
            )


def load_messages(
    path: str | Path, key_filter: Callable[[str], bool] | None = None
) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Every message of a recording decoded, per key: ``{key: [(log_time_ns, msg), ...]}``."""
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    for rec in iter_recording(path, key_filter):
        if rec.schema is None:
            continue
        try:
            msg = rec.decode()
        except (ValueError, msgpack.UnpackException):
            continue
        out.setdefault(rec.key, []).append((rec.log_time_ns, msg))
    return out
