"""Wire codec: round trips for every type, golden bytes, typed rejection of bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from samples import sample_messages, tag

from tagvio import schema, wire
from tagvio.errors import WireError

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"


def same(a: object, b: object) -> bool:
    """Equality that treats NaN == NaN (velocity 'unknown')."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("name", list(schema.MESSAGES))
def test_round_trip_every_message(name: str) -> None:
    msg = sample_messages()[name]
    back = wire.decode(wire.encode(msg), expect=name)
    assert same(back, msg)


@pytest.mark.parametrize("name", list(schema.MESSAGES))
def test_encoding_is_msgpack_python_byte_for_byte(name: str) -> None:
    """wire.encode (msgspec's encoder) writes exactly what msgpack.packb(use_bin_type=True) writes.

    Besides the samples: numpy arrays and scalars (through the same hook), the int, float and
    bin edge cases, so receivers built on msgpack-python and old recordings see the same bytes.
    """
    msg = sample_messages()[name]
    extra = {
        "arr": np.arange(6.0).reshape(2, 3),
        "np": [np.float32(1.5), np.int64(-3), np.bool_(True), np.float64(1e300)],
        "ints": [0, -1, 127, 128, -33, 2**16, 2**32, 2**64 - 1, -(2**63)],
        "floats": [0.0, -0.0, math.nan, math.inf, 1e-310],
        "bin": [b"", b"x" * 300, bytearray(b"yz"), memoryview(b"mv")],
        "str": ["", "é" * 40, "k" * 70000],
        "none_bool": [None, True, False, (1, 2)],
    }
    for m in (msg, {**msg, "extra": extra}):
        assert wire.encode(m, check=False) == msgpack.packb(m, use_bin_type=True, default=wire._default)


@pytest.mark.parametrize("n", [0, 1, 255, 256, 65535, 65536, 480 * 720])
def test_encode_parts_joined_are_the_encoded_bytes(n: int) -> None:
    """head + tail == msgpack.packb of the message for a binary last field of every bin size
    (bin8, bin16, bin32 at their edges), the tail the message's own bytes object (not a copy)."""
    data = bytes(range(256)) * (n // 256) + bytes(n % 256)
    frame = {**sample_messages()["tagvio.Frame/1"], "exposure_s": 0.008}
    frame.pop("data")
    frame["data"] = data
    head, tail = wire.encode_parts(frame)
    assert tail is data
    assert head + tail == msgpack.packb(frame, use_bin_type=True)


def test_encode_parts_of_a_message_without_a_binary_tail() -> None:
    """A last field that is not binary (or a binary one elsewhere) leaves the tail empty."""
    det = sample_messages()["tagvio.Detections/1"]
    moved = {"data": b"xy", **det}
    for msg in (det, moved):
        head, tail = wire.encode_parts(msg)
        assert tail == b""
        assert head == msgpack.packb(msg, use_bin_type=True)


def test_every_schema_has_a_sample() -> None:
    assert set(sample_messages()) == set(schema.MESSAGES)


@pytest.mark.parametrize("name", list(schema.MESSAGES))
def test_schema_files_match_the_specs(name: str) -> None:
    """schemas/*.json are generated from tagvio.schema (python -m tagvio.schema schemas)."""
    path = SCHEMAS / f"{schema.schema_family(name).removeprefix('tagvio.')}.json"
    assert json.loads(path.read_text()) == schema.json_schema(name)


def test_compiled_fast_path_is_built_from_the_specs(monkeypatch: pytest.MonkeyPatch) -> None:
    """tagvio/schema_fast.pyx is fast_source()'s text (generated, never edited), FAST holds
    its compiled functions, and a compiled module of other specs is refused with the fix."""
    from tagvio import schema_fast

    assert schema.FAST_SOURCE.read_text() == schema.fast_source()
    assert set(schema.FAST) == set(schema.MESSAGES)
    assert all(type(f).__name__ == "cython_function_or_method" for f in schema.FAST.values())
    monkeypatch.setattr(schema_fast, "SOURCE_SHA256", "0" * 64)
    with pytest.raises(ImportError, match=r"python -m tagvio.schema schemas/.*make venv"):
        schema._compiled_fast()


@pytest.mark.parametrize("name", list(schema.MESSAGES))
def test_json_schema_agrees_with_the_validator(name: str) -> None:
    """The published JSON Schema accepts the sample (bytes shown as a string, NaN as null)."""

    def jsonable(v: object) -> object:
        if isinstance(v, bytes):
            return "<bin>"
        if isinstance(v, float) and math.isnan(v):
            return 0.0
        if isinstance(v, dict):
            return {k: jsonable(x) for k, x in v.items()}
        if isinstance(v, list):
            return [jsonable(x) for x in v]
        return v

    msg = jsonable(sample_messages()[name])
    jsonschema.validate(msg, schema.json_schema(name))
    bad = dict(msg)  # type: ignore[arg-type]
    bad.pop("stamp_ns")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema.json_schema(name))
    with pytest.raises(WireError):
        wire.validate({**sample_messages()[name], "stamp_ns": "x"})


def test_golden_bytes_of_a_setpoint() -> None:
    """msgpack layout is fixed: a map, keys in insertion order, floats as float64."""
    msg = sample_messages()["tagvio.Setpoint/1"]
    data = wire.encode(msg)
    assert data[:1] == b"\x8a"  # fixmap of 10 entries
    assert data[1:8] == b"\xa6schema"
    assert b"\xcb\x3f\xf0\x00\x00\x00\x00\x00\x00" in data  # 1.0 as float64
    assert msgpack.unpackb(data)["schema"] == "tagvio.Setpoint/1"


@pytest.mark.parametrize(
    ("mutate", "kind", "match"),
    [
        (lambda m: m.update(schema="tagvio.Detections/9"), "schema", "reads tagvio.Detections/1"),
        (lambda m: m.pop("schema"), "schema", "without a 'schema'"),
        (
            lambda m: m.update(tags=[{**tag(), "corners_px": [[0, 0]] * 3}]),
            "invalid",
            r"tags\[0\].corners_px",
        ),
        (lambda m: m.update(tags=[{**tag(), "id": -1}]), "invalid", r"tags\[0\].id"),
        (lambda m: m.update(tags=[{**tag(), "center_px": [float("nan"), 0.0]}]), "invalid", "finite"),
        (lambda m: m.update(tags=[{**tag(), "decision_margin": float("inf")}]), "invalid", "finite"),
        (lambda m: m.update(detector_ms="fast"), "invalid", "detector_ms"),
        (lambda m: m.update(tags=[tag()] * 2001), "invalid", "2000 items"),
        (lambda m: m.update(stamp_ns=-5), "invalid", "stamp_ns"),
        (lambda m: m.update(seq=True), "invalid", "seq"),
    ],
)
def test_bad_detections_are_rejected_with_a_kind(mutate, kind: str, match: str) -> None:
    msg = sample_messages()["tagvio.Detections/1"]
    mutate(msg)
    with pytest.raises(WireError, match=match) as err:
        wire.decode(msgpack.packb(msg))
    assert err.value.kind == kind


def test_nan_allowed_only_where_declared() -> None:
    vp = sample_messages()["tagvio.VisionPose/1"]
    wire.validate(vp)  # v may be NaN (unknown velocity)
    vp["cov"] = [float("nan")] * 36
    with pytest.raises(WireError, match="cov"):
        wire.validate(vp)
    vp = sample_messages()["tagvio.VisionPose/1"]
    vp["p"] = [0.0, float("nan"), 0.0]
    with pytest.raises(WireError, match="VisionPose/1.p"):
        wire.validate(vp)


@pytest.mark.parametrize(
    "data", [b"", b"\xc1", b"\x92\x01", b"\xa3abc", bytes(range(40)), b"\xdf\xff\xff\xff\xff"]
)
def test_garbage_bytes_raise_wire_error(data: bytes) -> None:
    with pytest.raises(WireError):
        wire.decode(data)


def test_frame_size_must_match_encoding() -> None:
    f = sample_messages()["tagvio.Frame/1"]
    f["data"] = b"\x00" * 7
    with pytest.raises(WireError, match="needs 8 bytes"):
        wire.validate(f)
    f.update(encoding="jpeg", data=b"\xff\xd8 not checked here")
    wire.validate(f)


def test_expect_rejects_other_types() -> None:
    data = wire.encode(sample_messages()["tagvio.Truth/1"])
    with pytest.raises(WireError, match="expected tagvio.Detections/1") as err:
        wire.decode(data, expect="tagvio.Detections/1")
    assert err.value.kind == "schema"


def test_numpy_values_encode_and_arrays_travel_as_bin() -> None:
    msg = sample_messages()["tagvio.Truth/1"]
    msg["p"] = np.array([1.0, 2.0, 3.0])
    msg["seq"] = np.int64(4)
    back = wire.decode(wire.encode(msg))
    assert back["p"] == [1.0, 2.0, 3.0] and back["seq"] == 4
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    packed = msgpack.unpackb(msgpack.packb(wire.pack_array(a)))
    out = wire.unpack_array(packed)
    assert out.dtype == np.float32 and np.array_equal(out, a)
    with pytest.raises(WireError, match="needs 48 bytes"):
        wire.unpack_array({**packed, "data": packed["data"][:-1]})
    with pytest.raises(WireError, match="object arrays"):
        wire.unpack_array({"dtype": "O", "shape": [1], "data": b"12345678"})


def test_encode_refuses_an_invalid_message() -> None:
    msg = sample_messages()["tagvio.Setpoint/1"]
    msg["yaw"] = float("nan")
    with pytest.raises(WireError, match="yaw"):
        wire.encode(msg)


def test_health_snapshot_is_always_valid() -> None:
    """A future stamp (negative latency) or NaN is counted, never put into the message."""
    from tagvio.health import HealthStats

    h = HealthStats("det")
    h.observe_ms("age", -3.0)
    h.observe_ms("age", float("nan"))
    h.observe_ms("age", 2.0)
    h.tick("in")
    h.count("bad_input")
    snap = wire.decode(wire.encode(h.snapshot()), expect="tagvio.Health/1")
    assert snap["latency_ms"]["age"]["p50"] == 2.0 and snap["counters"]["age.invalid"] == 2
