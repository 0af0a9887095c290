"""MCAP layout of a recording, pacing, and reading a torn file (key filters: tests/core/test_bus.py)."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from services.recorder.mcapio import McapRecorder, iter_recording, load_messages
from services.recorder.replay import paced
from tagvio import keys, wire
from tagvio.clock import SimClock
from tagvio.schema import json_schema


def _setpoint(seq: int, stamp_ns: int) -> bytes:
    return wire.encode(
        {
            **wire.header("tagvio.Setpoint/1", stamp_ns=stamp_ns, seq=seq, source="offboard"),
            "p": [1.0, 2.0, -0.8],
            "v": [0.0, 0.0, 0.0],
            "a": [0.0, 0.0, 0.0],
            "yaw": 0.0,
            "yaw_rate": 0.0,
        }
    )


def _truth(seq: int, stamp_ns: int) -> bytes:
    return wire.encode(
        {
            **wire.header("tagvio.Truth/1", stamp_ns=stamp_ns, seq=seq, source="sim"),
            "p": [1.0, 2.0, -0.8],
            "q": [1.0, 0.0, 0.0, 0.0],
            "v": [0.0, 0.0, 0.0],
            "w": [0.0, 0.0, 0.0],
        }
    )


def test_layout_one_channel_per_key_with_json_schemas(tmp_path: Path) -> None:
    """1. record two message types and an opaque payload. 2. read with mcap's own reader.
    Result: one channel per key, msgpack encoding, jsonschema schemas equal to tagvio's, every message.
    """
    clock = SimClock()
    out = tmp_path / "r.mcap"
    with McapRecorder(out, clock=clock) as rec:
        for i in range(50):
            rec.write(keys.setpoint(), _setpoint(i + 1, clock.now_ns()))
            rec.write(keys.truth(), _truth(i + 1, clock.now_ns()))
            clock.advance(0.05)
        rec.write("tagvio/uav0/map", b"tagvio_map: 1\n")
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {keys.setpoint(), keys.truth(), "tagvio/uav0/map"}
        sp = topics[keys.setpoint()]
        assert sp.message_encoding == "msgpack"
        schema = summary.schemas[sp.schema_id]
        assert schema.name == "tagvio.Setpoint/1" and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == json_schema("tagvio.Setpoint/1")
        assert topics["tagvio/uav0/map"].schema_id == 0
        msgs = list(reader.iter_messages())
    assert len(msgs) == 101
    _, ch, m = msgs[2]
    decoded = wire.decode(m.data)
    assert m.publish_time == decoded["stamp_ns"] and ch.topic == keys.setpoint()
    per_key = load_messages(out)
    assert [m["seq"] for _, m in per_key[keys.truth()]] == list(range(1, 51))


def test_torn_file_reads_to_last_whole_chunk(tmp_path: Path) -> None:
    """1. record with flushes, never close. 2. cut the file in the middle of the last chunk.
    Result: every message of the earlier chunks reads back, in order, and nothing raises.
    """
    clock = SimClock()
    out = tmp_path / "torn.mcap"
    rec = McapRecorder(out, clock=clock, chunk_size=4096, flush_s=0.5)
    for i in range(400):
        rec.write(keys.setpoint(), _setpoint(i + 1, clock.now_ns()))
        clock.advance(0.05)
    rec.flush()
    whole = out.stat().st_size
    for j in range(400, 450):
        rec.write(keys.setpoint(), _setpoint(j + 1, clock.now_ns()))
    rec.flush()
    data = out.read_bytes()
    rec.close()
    (tmp_path / "cut.mcap").write_bytes(data[: whole + (len(data) - whole) // 2])
    seqs = [msgpack.unpackb(r.data)["seq"] for r in iter_recording(tmp_path / "cut.mcap")]
    # all of the first 400 (flushed), then the whole chunks of the torn tail only
    assert seqs == list(range(1, len(seqs) + 1)) and 400 <= len(seqs) < 450
    with pytest.raises(Exception):  # noqa: B017 - the library itself stops at the torn chunk
        list(iter_recording(tmp_path / "cut.mcap", truncated_ok=False))


def test_paced_keeps_the_recorded_spacing() -> None:
    """Replay pacing: each record waits until t0 + (log_time - log_t0) / rate."""
    from services.recorder.mcapio import Record

    recs = [Record("k", t, t, None, b"") for t in (0, 100_000_000, 300_000_000, 300_000_000)]
    now = [10.0]
    sleeps: list[float] = []

    def sleep(dt: float) -> bool:
        sleeps.append(round(dt, 9))
        now[0] += dt
        return False

    out = list(paced(iter(recs), 2.0, sleep=sleep, monotonic=lambda: now[0]))
    assert len(out) == 4 and sleeps == [0.05, 0.1]
    assert list(paced(iter(recs), 0.0, sleep=sleep)) == recs and len(sleeps) == 2
