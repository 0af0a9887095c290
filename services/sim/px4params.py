"""The PX4 parameters the simulator honours, readable and settable over MAVLink.

The parameter protocol is PX4's: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET,
answered by PARAM_VALUE; INT32 values travel bytewise in the float field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), as PX4 does. Setting a parameter changes
the running autopilot at once (EKF2 re-reads most parameters on change as well).

| name | type | unit | maps to |
|---|---|---|---|
| EKF2_EV_CTRL | INT32 | bitmask | EkfParams.ev_ctrl |
| EKF2_EV_DELAY | REAL32 | ms | EkfParams.ev_delay_ms |
| EKF2_EV_NOISE_MD | INT32 | - | EkfParams.ev_noise_md |
| EKF2_EVP_NOISE, EKF2_EVA_NOISE, EKF2_EVV_NOISE | REAL32 | m, rad, m/s | noise floors |
| EKF2_EVP_GATE, EKF2_EVA_GATE, EKF2_EVV_GATE | REAL32 | SD | innovation gates |
| EKF2_EV_QMIN | INT32 | - | EkfParams.ev_qmin |
| EKF2_NOAID_TOUT | INT32 | us | EkfParams.noaid_tout_s |
| EKF2_HGT_REF | INT32 | - | 3 (vision); other values are stored, not simulated |
| EKF2_EV_POS_X/Y/Z | REAL32 | m | stored only (the simulator's vision is the body origin) |
| COM_OF_LOSS_T | REAL32 | s | Config.com_of_loss_t |
| COM_OBL_ACT | INT32 | - | 0 land, 1 hold (Config.com_obl_act) |
| COM_DISARM_LAND | REAL32 | s | Config.com_disarm_land |
| MIS_TAKEOFF_ALT | REAL32 | m | Config.mis_takeoff_alt |
| MAV_ODOM_LP | INT32 | - | 1: the ODOMETRY stream echoes the received vision (loopback) |
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.sim.autopilot import Autopilot

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class Param:
    """One parameter: its MAVLink type and how to read and write it on an autopilot."""

    name: str
    type: int
    get: Callable[[Autopilot], float]
    set: Callable[[Autopilot, float], None]


def _ekf(
    field: str, scale: float = 1.0
) -> tuple[Callable[[Autopilot], float], Callable[[Autopilot, float], None]]:
    def get(ap: Autopilot) -> float:
        return float(getattr(ap.ekf.prm, field)) * scale

    def put(ap: Autopilot, v: float) -> None:
        old = getattr(ap.ekf.prm, field)
        value = type(old)(v / scale) if not isinstance(old, int) else round(v / scale)
        changes: dict[str, Any] = {field: value}
        ap.ekf.prm = dataclasses.replace(ap.ekf.prm, **changes)

    return get, put


def _cfg(field: str) -> tuple[Callable[[Autopilot], float], Callable[[Autopilot, float], None]]:
    def get(ap: Autopilot) -> float:
        return float(getattr(ap.cfg, field))

    def put(ap: Autopilot, v: float) -> None:
        changes: dict[str, Any] = {field: float(v)}
        ap.cfg = dataclasses.replace(ap.cfg, **changes)

    return get, put


def _store(
    name: str, default: float
) -> tuple[Callable[[Autopilot], float], Callable[[Autopilot, float], None]]:
    def get(ap: Autopilot) -> float:
        return float(ap.stored_params.get(name, default))

    def put(ap: Autopilot, v: float) -> None:
        ap.stored_params[name] = v

    return get, put


def _obl() -> tuple[Callable[[Autopilot], float], Callable[[Autopilot, float], None]]:
    def get(ap: Autopilot) -> float:
        return 1.0 if ap.cfg.com_obl_act == "hold" else 0.0

    def put(ap: Autopilot, v: float) -> None:
        ap.cfg = dataclasses.replace(ap.cfg, com_obl_act="hold" if round(v) == 1 else "land")

    return get, put


_I, _F = MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32
PARAMS: tuple[Param, ...] = tuple(
    Param(n, t, *acc)
    for n, t, acc in (
        ("EKF2_EV_CTRL", _I, _ekf("ev_ctrl")),
        ("EKF2_EV_DELAY", _F, _ekf("ev_delay_ms")),
        ("EKF2_EV_NOISE_MD", _I, _ekf("ev_noise_md")),
        ("EKF2_EVP_NOISE", _F, _ekf("evp_noise")),
        ("EKF2_EVA_NOISE", _F, _ekf("eva_noise")),
        ("EKF2_EVV_NOISE", _F, _ekf("evv_noise")),
        ("EKF2_EVP_GATE", _F, _ekf("evp_gate")),
        ("EKF2_EVA_GATE", _F, _ekf("eva_gate")),
        ("EKF2_EVV_GATE", _F, _ekf("evv_gate")),
        ("EKF2_EV_QMIN", _I, _ekf("ev_qmin")),
        ("EKF2_NOAID_TOUT", _I, _ekf("noaid_tout_s", 1e6)),
        ("EKF2_HGT_REF", _I, _store("EKF2_HGT_REF", 3)),
        ("EKF2_EV_POS_X", _F, _store("EKF2_EV_POS_X", 0.0)),
        ("EKF2_EV_POS_Y", _F, _store("EKF2_EV_POS_Y", 0.0)),
        ("EKF2_EV_POS_Z", _F, _store("EKF2_EV_POS_Z", 0.0)),
        ("COM_OF_LOSS_T", _F, _cfg("com_of_loss_t")),
        ("COM_OBL_ACT", _I, _obl()),
        ("COM_DISARM_LAND", _F, _cfg("com_disarm_land")),
        ("MIS_TAKEOFF_ALT", _F, _cfg("mis_takeoff_alt")),
        ("MAV_ODOM_LP", _I, _store("MAV_ODOM_LP", 0)),
    )
)
BY_NAME = {p.name: p for p in PARAMS}


def encode_value(p: Param, v: float) -> float:
    """The float carried in PARAM_VALUE: INT32 bytewise (PX4), REAL32 as is."""
    if p.type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<f", struct.pack("<i", round(v)))[0])
    return float(v)


def decode_value(p: Param, raw: float, raw_type: int) -> float | None:
    """The value of a PARAM_SET; None when the type does not match or the value is not finite."""
    if raw_type != p.type:
        return None
    if p.type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return raw if math.isfinite(raw) else None


def param_id(raw: Any) -> str:
    """A PARAM_* message's param_id as text (pymavlink gives str or bytes, NUL-padded)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]
