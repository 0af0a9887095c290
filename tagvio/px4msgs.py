"""px4_msgs over Zenoh the way PX4 v1.17's own Zenoh module speaks them: keys, type hashes, CDR.

PX4's ``zenoh`` module (src/modules/zenoh) publishes and subscribes uORB topics as CDR-encoded
px4_msgs on the key expressions rmw_zenoh uses:

    <domain>/<topic>/px4_msgs::msg::dds_::<Type>_/RIHS01_<sha256 of the type description>

e.g. ``0/fmu/in/vehicle_visual_odometry/px4_msgs::msg::dds_::VehicleOdometry_/RIHS01_4295b96a...``.
The type descriptions are PX4's own ``.msg`` files (tagvio/px4_msgs/, copied from PX4 v1.17.0
with its BSD licence), read by the ``rosbags`` typestore, which also computes the RIHS01 hash
as rosidl does (PX4's build runs rosidl's generator on the same files, package ``px4_msgs``;
a test checks the hashes against the keys PX4 SITL declares). A payload is the 4-byte CDR
header (little endian, XCDR1) followed by the fields in ``.msg`` order.

PX4 v1.17.0's subscriber drops every payload longer than the uORB struct + 4 bytes
(uorb_subscriber.hpp ``max_payload_size = o_size + 4``), but CDR keeps the ``.msg`` field order
and pads for alignment while the uORB struct is sorted by size: a VehicleOdometry is 118 bytes
of CDR against a limit of 116, so PX4 v1.17.0 silently discards every one (fixed upstream by
PX4 pull request 27699, "allow CDR padding margin in subscriber payload guard"). :func:`encode`
with ``limit`` cuts such a payload to the limit; PX4 then reads the cut fields (the last two
bytes of VehicleOdometry: ``reset_counter`` and ``quality``) from beyond the payload, which is
why :data:`V117_TRUNCATED_FIELDS` names them and the bridge README says what that costs.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MSG_DIR = Path(__file__).resolve().parent / "px4_msgs"
PACKAGE = "px4_msgs"
CDR_HEADER = b"\x00\x01\x00\x00"
"""CDR_LE, XCDR1 (what PX4's publisher writes and its subscriber skips unread)."""

V117_UORB_SIZE = {
    "VehicleOdometry": 112,
    "TrajectorySetpoint": 64,
    "VehicleCommand": 56,
    "OffboardControlMode": 16,
    "OnboardComputerStatus": 240,
}
"""sizeof(the uORB struct) of the /fmu/in types we send, PX4 v1.17.0 SITL (x86_64).

PX4's publisher sends 4 + sizeof + 24 bytes (uorb_publisher.hpp): its /fmu/out payloads were
140, 92 and 84 bytes for the first three; the last two are the struct layout PX4's generator
makes (fields sorted by size, padded to 8). tests/px4 checks all five against PX4 SITL's echoes."""

V117_TRUNCATED_FIELDS = {"VehicleOdometry": ("reset_counter", "quality")}
"""Fields PX4 v1.17.0 reads from beyond a payload cut to its limit (see the module docstring)."""


@functools.cache
def typestore() -> Any:
    """The rosbags typestore of every .msg in tagvio/px4_msgs (built once)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types: dict[str, Any] = {}
    for f in sorted(MSG_DIR.glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"{PACKAGE}/msg/{f.stem}"))
    store.register(types)
    return store


def full_name(type_name: str) -> str:
    """``VehicleOdometry`` -> ``px4_msgs/msg/VehicleOdometry``."""
    return f"{PACKAGE}/msg/{type_name}"


def type_hash(type_name: str) -> str:
    """``RIHS01_<64 hex>`` of one type, as rosidl (and so PX4's build) computes it."""
    return str(typestore().hash_rihs01(full_name(type_name)))


def topic_key(topic: str, type_name: str, domain: int = 0) -> str:
    """The rmw_zenoh key PX4 uses for ``topic`` (``/fmu/in/...``): see the module docstring."""
    if not topic.startswith("/"):
        raise ValueError(f"topic {topic!r} must start with /")
    return f"{domain}{topic}/{PACKAGE}::msg::dds_::{type_name}_/{type_hash(type_name)}"


def constant(type_name: str, name: str) -> int:
    """A constant of a .msg (e.g. VehicleCommand.VEHICLE_CMD_DO_SET_MODE)."""
    return int(getattr(typestore().types[full_name(type_name)], name))


_DTYPES = {
    "bool": np.bool_,
    "float32": np.float32,
    "float64": np.float64,
    "uint8": np.uint8,
    "int8": np.int8,
    "uint16": np.uint16,
    "int16": np.int16,
    "uint32": np.uint32,
    "int32": np.int32,
    "uint64": np.uint64,
    "int64": np.int64,
}


def _field_defaults(type_name: str) -> dict[str, Any]:
    """Zero values for every field of a type (arrays of their dtype and length)."""
    from rosbags.typesys.store import Nodetype

    out: dict[str, Any] = {}
    for name, (kind, desc) in typestore().fielddefs[full_name(type_name)][1]:
        if kind == Nodetype.ARRAY:
            (_, (base, _)), count = desc
            out[name] = np.zeros(count, dtype=_DTYPES[base])
        elif kind == Nodetype.BASE:
            out[name] = False if desc[0] == "bool" else 0.0 if desc[0].startswith("float") else 0
        else:
            raise TypeError(f"{type_name}.{name}: nested types are not used by the bridge")
    return out


def make(type_name: str, **fields: Any) -> Any:
    """A message of ``type_name``: ``fields`` over zeros (sequences become arrays of the field's dtype)."""
    cls = typestore().types[full_name(type_name)]
    vals = _field_defaults(type_name)
    for k, v in fields.items():
        if k not in vals:
            raise KeyError(f"{type_name} has no field {k!r}")
        vals[k] = np.asarray(v, dtype=vals[k].dtype) if isinstance(vals[k], np.ndarray) else v
    return cls(**vals)


@dataclass(frozen=True)
class Encoded:
    """One payload to put on a PX4 key, and how many bytes of it were cut to PX4's limit."""

    payload: bytes
    cut: int


def encode(msg: Any, *, limit: int | None = None) -> Encoded:
    """CDR (4-byte header + fields); with ``limit``, cut to at most that many bytes (see above)."""
    data = bytes(typestore().serialize_cdr(msg, msg.__msgtype__))
    if limit is not None and len(data) > limit:
        return Encoded(data[:limit], len(data) - limit)
    return Encoded(data, 0)


@functools.cache
def cdr_size(type_name: str) -> int:
    """Bytes of one CDR payload of ``type_name`` (header included; our types have fixed sizes)."""
    return len(encode(make(type_name)).payload)


def decode(payload: bytes, type_name: str) -> Any:
    """A CDR payload PX4 published -> the message.

    PX4's publisher sends its whole buffer, 4 + sizeof(uORB struct) + 24 bytes
    (uorb_publisher.hpp), i.e. more than the CDR: the bytes past the type's size are ignored.

    Raises:
        ValueError: too short, not little-endian CDR, or undecodable.
    """
    from rosbags.serde import SerdeError

    need = cdr_size(type_name)
    if len(payload) < need or payload[:2] != CDR_HEADER[:2]:
        raise ValueError(f"{type_name}: {len(payload)} bytes, expected >= {need} of little-endian CDR")
    try:
        return typestore().deserialize_cdr(payload[:need], full_name(type_name))
    except (SerdeError, ValueError, TypeError) as err:
        raise ValueError(f"{type_name}: undecodable CDR: {err}") from err


def v117_limit(type_name: str) -> int | None:
    """The payload limit of PX4 v1.17.0's subscriber for a type we send (None: unknown type)."""
    size = V117_UORB_SIZE.get(type_name)
    return None if size is None else size + 4
