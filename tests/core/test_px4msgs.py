"""tagvio.px4msgs: px4_msgs CDR and rmw_zenoh keys against independent constructions and PX4's own keys."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest

from tagvio import px4msgs

KEYS = Path(__file__).resolve().parents[1] / "data" / "px4-zenoh" / "keys.txt"


def _odometry_by_hand(
    ts: int, ts_sample: int, pos: tuple[float, ...], q: tuple[float, ...], rc: int, quality: int
) -> bytes:
    """VehicleOdometry as XCDR1 little endian, written from the .msg field order and CDR alignment."""
    nan3 = (math.nan,) * 3
    body = struct.pack("<QQB3x3f4fB3x", ts, ts_sample, 2, *pos, *q, 3)  # pose_frame FRD, BODY_FRD
    body += struct.pack("<3f3f3f3f3f", *nan3, *nan3, 1e-4, 2e-4, 3e-4, 4e-4, 5e-4, 6e-4, *nan3)
    body += struct.pack("<Bb", rc, quality)
    return b"\x00\x01\x00\x00" + body


def _odometry(**kw: object) -> object:
    nan3 = [math.nan] * 3
    fields = dict(
        timestamp=11,
        timestamp_sample=7,
        pose_frame=2,
        position=[1.0, -2.0, -0.5],
        q=[0.5, 0.5, -0.5, 0.5],
        velocity_frame=3,
        velocity=nan3,
        angular_velocity=nan3,
        position_variance=[1e-4, 2e-4, 3e-4],
        orientation_variance=[4e-4, 5e-4, 6e-4],
        velocity_variance=nan3,
        reset_counter=9,
        quality=77,
    )
    fields.update(kw)
    return px4msgs.make("VehicleOdometry", **fields)


def test_vehicle_odometry_cdr_equals_a_hand_packed_xcdr1_payload() -> None:
    """The typestore's CDR is byte for byte the .msg order with XCDR1 alignment (NaNs compared as bytes)."""
    got = px4msgs.encode(_odometry()).payload
    want = _odometry_by_hand(11, 7, (1.0, -2.0, -0.5), (0.5, 0.5, -0.5, 0.5), 9, 77)
    assert got == want
    assert len(got) == 118  # PX4 v1.17.0 accepts at most sizeof(uORB struct) 112 + 4


def test_v117_cut_drops_exactly_reset_counter_and_quality() -> None:
    """Cut to PX4 v1.17.0's limit: 116 bytes, the hand-packed payload minus its last two fields."""
    enc = px4msgs.encode(_odometry(), limit=px4msgs.v117_limit("VehicleOdometry"))
    assert enc.cut == 2 and len(enc.payload) == 116
    full = _odometry_by_hand(11, 7, (1.0, -2.0, -0.5), (0.5, 0.5, -0.5, 0.5), 9, 77)
    assert enc.payload == full[:116] and full[116:] == struct.pack("<Bb", 9, 77)
    assert px4msgs.V117_TRUNCATED_FIELDS["VehicleOdometry"] == ("reset_counter", "quality")


def test_decode_ignores_pxs_trailing_buffer_and_rejects_garbage() -> None:
    """PX4 publishes 4 + sizeof(struct) + 24 bytes (140 for VehicleOdometry): decoded; short/BE refused."""
    payload = px4msgs.encode(_odometry()).payload
    m = px4msgs.decode(payload + bytes(140 - len(payload)), "VehicleOdometry")
    assert m.timestamp_sample == 7 and list(m.position) == [1.0, -2.0, -0.5] and m.quality == 77
    with pytest.raises(ValueError):
        px4msgs.decode(payload[:50], "VehicleOdometry")
    with pytest.raises(ValueError):
        px4msgs.decode(b"\x00\x00\x00\x00" + payload[4:], "VehicleOdometry")  # CDR_BE


def test_type_hashes_equal_the_keys_px4_declared() -> None:
    """Every key PX4 v1.17.0 SITL declared (tests/data/px4-zenoh/keys.txt) is the one we compute."""
    lines = [ln for ln in KEYS.read_text().splitlines() if ln]
    assert len(lines) == 8
    for key in lines:
        domain, rest = key.split("/", 1)
        topic, type_part, _ = ("/" + rest).rsplit("/", 2)
        type_name = type_part.split("::")[-1].rstrip("_")
        assert px4msgs.topic_key(topic, type_name, int(domain)) == key


def test_a_changed_definition_changes_the_hash() -> None:
    """The hash depends on the fields (so a PX4 with another VehicleOdometry would not match)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    text = (px4msgs.MSG_DIR / "VehicleOdometry.msg").read_text().replace("int8 quality", "int16 quality")
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(text, "px4_msgs/msg/VehicleOdometry"))
    assert store.hash_rihs01("px4_msgs/msg/VehicleOdometry") != px4msgs.type_hash("VehicleOdometry")
