"""The autopilot's MAVLink side: bytes in, bytes out, PX4's rules, no socket.

Lockstep API (the experiment and the px4bridge tests exchange bytes in memory)::

    from tagvio.clock import SimClock
    from services.sim.config import Config
    from services.sim.autopilot import Autopilot
    from services.sim.mavlink_endpoint import MavlinkEndpoint

    clock = SimClock()
    ap = Autopilot(Config(vehicle="qr01"), clock=clock)
    ep = MavlinkEndpoint(ap)                 # one per link (PX4 runs one instance per link)
    while ...:
        for datagram in bridge_out:          # bytes the bridge wrote (one UDP datagram each)
            ep.receive(datagram)             # arrival time = the autopilot's clock now
        clock.advance(0.004); ap.step(0.004) # keep the shared clock and the sim together
        bridge_in = ep.poll_outgoing()       # list[bytes]: one MAVLink 2 message each

``receive(data, now_us=None)`` treats ``data`` as one datagram: a message cut short at its
end is counted (``truncated``) and discarded, never glued to the next datagram. The live
service wraps the same object with a UDP socket (service.py).

What it does, as PX4 (src/modules/mavlink/mavlink_receiver.cpp, src/lib/timesync):
- HEARTBEAT 1 Hz: MAV_TYPE_QUADROTOR / HEXAROTOR, MAV_AUTOPILOT_PX4, base_mode with
  CUSTOM_MODE_ENABLED (+ SAFETY_ARMED), custom_mode = main << 16 | sub << 24 (OFFBOARD = 6).
- TIMESYNC (#111, ns): answers requests (tc1 == 0) with tc1 = now_ns, ts1 = request.ts1;
  sends its own requests (10 Hz) and filters the replies (timesync.py).
- ODOMETRY (#331): time_usec through Timesync.sync_stamp (arrival time until converged);
  frame_id LOCAL_NED / LOCAL_FRD used as is, LOCAL_ENU / LOCAL_FLU converted, other frames:
  position dropped; covariance used unless estimator_type is NAIVE; estimator_type
  UNKNOWN/NAIVE/VISION/VIO -> vision fusion, MOCAP -> the mocap topic (counted, not fused by
  EKF2), others rejected; quality and reset_counter passed on (EKF2_EV_QMIN, resets).
- VISION_POSITION_ESTIMATE (#102): always NED, Euler angles, same stamping.
- SET_POSITION_TARGET_LOCAL_NED: type_mask honoured (position, velocity, acceleration
  feed-forward, yaw, yaw rate), LOCAL_NED / LOCAL_FRD / BODY_NED frames.
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE for the PX4
  parameters in px4params.py (EKF2_EV_*, COM_OF_LOSS_T, MAV_ODOM_LP, ...), INT32 bytewise.
- COMMAND_LONG / COMMAND_INT -> COMMAND_ACK: DO_SET_MODE, COMPONENT_ARM_DISARM (21196 = force), NAV_LAND,
  NAV_TAKEOFF, SET_MESSAGE_INTERVAL, REQUEST_MESSAGE; anything else MAV_RESULT_UNSUPPORTED.
- STATUSTEXT for commander events (armed, mode changes, failsafes, landed, disarmed).
- Streams ODOMETRY, ATTITUDE_QUATERNION, ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU,
  EXTENDED_SYS_STATE, SYS_STATUS at Config.stream_rates_hz. Outgoing ODOMETRY is PX4's:
  frame_id LOCAL_NED, time_usec = the estimate's IMU sample time, child_frame_id LOCAL_NED
  with NED velocity (PX4 >= 1.14) or, with ``odometry_velocity_frame: body_frd``, BODY_FRD
  with the velocity in body axes (PX4 <= 1.13).
- Never acts on: undecodable bytes (bad CRC, bad prefix, unknown id, truncated), our own
  echo, systems outside Config.peer_sysids, messages targeted at another system or
  component. Each is counted in ``counters`` and logged once per kind.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from services.sim.autopilot import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    Autopilot,
    CommandResult,
    NavState,
)
from services.sim.config import Config
from services.sim.control import Setpoint
from services.sim.ekf import VisionSample
from services.sim.px4params import BY_NAME, PARAMS, decode_value, encode_value, param_id
from services.sim.quat import euler_of, q_from_euler, yaw_of
from services.sim.timesync import Timesync
from tagvio.geometry import unit_quat_to_rot

log = logging.getLogger("tagvio.sim.mavlink")

_STREAM_IDS = {
    "HEARTBEAT": mav.MAVLINK_MSG_ID_HEARTBEAT,
    "ATTITUDE_QUATERNION": mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ODOMETRY": mav.MAVLINK_MSG_ID_ODOMETRY,
    "HIGHRES_IMU": mav.MAVLINK_MSG_ID_HIGHRES_IMU,
    "EXTENDED_SYS_STATE": mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "SYS_STATUS": mav.MAVLINK_MSG_ID_SYS_STATUS,
    "TIMESYNC": mav.MAVLINK_MSG_ID_TIMESYNC,
}
_ID_STREAMS = {v: k for k, v in _STREAM_IDS.items()}
FORCE_MAGIC = 21196
_VISION_TYPES = {
    mav.MAV_ESTIMATOR_TYPE_UNKNOWN,
    mav.MAV_ESTIMATOR_TYPE_NAIVE,
    mav.MAV_ESTIMATOR_TYPE_VISION,
    mav.MAV_ESTIMATOR_TYPE_VIO,
}


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _int(x: float) -> int:
    """A command parameter as an integer; NaN/inf (MAVLink's "unused") -> 0."""
    return round(x) if math.isfinite(x) else 0


class MavlinkEndpoint:
    """One MAVLink link of the simulated autopilot (PX4 runs one Mavlink instance per link)."""

    def __init__(self, ap: Autopilot, cfg: Config | None = None, *, name: str = "onboard") -> None:
        self.ap = ap
        self.cfg = cfg or ap.cfg
        self.name = name
        self.mav = mav.MAVLink(None, srcSystem=self.cfg.sysid, srcComponent=self.cfg.compid)
        self.mav.robust_parsing = True
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.timesync = Timesync(
            self.cfg.timesync_convergence_window, round(self.cfg.timesync_max_rtt_ms * 1000)
        )
        self.counters: Counter[str] = Counter()
        self._logged: set[str] = set()
        self._out: list[bytes] = []
        self.rates = {k: float(v) for k, v in self.cfg.stream_rates_hz.items() if k in _STREAM_IDS}
        self._next_due: dict[str, int] = {}
        self.peers: dict[tuple[int, int], dict[str, Any]] = {}
        self.mocap: list[VisionSample] = []
        self.last_vision: VisionSample | None = None
        self._looped_back: VisionSample | None = None
        self._events_seen = len(ap.events.items)

    # -- bookkeeping ---------------------------------------------------------------------

    def _count(self, kind: str, detail: str = "") -> None:
        self.counters[kind] += 1
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("mavlink %s: %s %s (further ones only counted)", self.name, kind, detail)

    def _now(self, now_us: int | None) -> int:
        return self.ap.time_us() if now_us is None else int(now_us)

    def _send(self, msg: Any) -> None:
        self._out.append(bytes(msg.pack(self.mav)))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.counters[f"tx.{msg.get_type()}"] += 1

    # -- input ---------------------------------------------------------------------------

    def receive(self, data: bytes, now_us: int | None = None) -> int:
        """Parse one datagram and act on it; returns how many messages were acted on."""
        now = self._now(now_us)
        self.counters["rx_bytes"] += len(data)
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception as err:  # pymavlink may raise struct/Value errors on hostile input
            self._count("bad_data.exception", repr(err))
            msgs = []
        if self.parser.buf_len() > 0:
            self._count("truncated", f"{self.parser.buf_len()} bytes left at the end of a datagram")
            self.parser.buf = bytearray()
            self.parser.buf_index = 0
            self.parser.expected_length = mav.HEADER_LEN_V1 + 2
        acted = 0
        for m in msgs:
            if self._handle(m, now):
                acted += 1
        return acted

    def _handle(self, m: Any, now: int) -> bool:
        t = m.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            kind = (
                "bad_crc"
                if "crc" in reason.lower()
                else "bad_prefix"
                if "prefix" in reason.lower()
                else "bad_data"
            )
            self._count(kind, reason)
            return False
        if t.startswith("UNKNOWN_"):
            self._count("unknown_msgid", t)
            return False
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.cfg.sysid, self.cfg.compid):
            self._count("own_echo", t)
            return False
        if self.cfg.peer_sysids and src[0] not in self.cfg.peer_sysids:
            self._count("foreign_system", f"{t} from system {src[0]}")
            return False
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        if ts not in (0, self.cfg.sysid) or (tc not in (0, self.cfg.compid) and t != "TIMESYNC"):
            self._count("foreign_target", f"{t} for {ts}/{tc}")
            return False
        self.counters[f"rx.{t}"] += 1
        handler = getattr(self, f"_on_{t.lower()}", None)
        if handler is None:
            self.counters["ignored"] += 1
            return False
        try:
            return bool(handler(m, now, src))
        except (ValueError, OverflowError, TypeError, ArithmeticError) as err:
            # hostile values (NaN/inf where an integer is meant, ...): count, never crash
            self._count("handler_error", f"{t}: {err!r}")
            return False

    def _on_heartbeat(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        self.peers[src] = {"type": m.type, "autopilot": m.autopilot, "last_us": now}
        return True

    # -- parameters (px4params.py) --------------------------------------------------------

    def _send_param(self, index: int) -> None:
        p = PARAMS[index]
        value = encode_value(p, p.get(self.ap))
        self._send(self.mav.param_value_encode(p.name.encode(), value, p.type, len(PARAMS), index))

    def _on_param_request_list(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        for i in range(len(PARAMS)):
            self._send_param(i)
        return True

    def _on_param_request_read(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        name = param_id(m.param_id)
        if m.param_index >= 0:
            if m.param_index >= len(PARAMS):
                self._count("param_unknown", f"index {m.param_index}")
                return False
            self._send_param(m.param_index)
            return True
        if name not in BY_NAME:
            self._count("param_unknown", name)
            return False
        self._send_param(PARAMS.index(BY_NAME[name]))
        return True

    def _on_param_set(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        name = param_id(m.param_id)
        p = BY_NAME.get(name)
        if p is None:
            self._count("param_unknown", name)
            return False
        value = decode_value(p, m.param_value, m.param_type)
        if value is None:
            self._count("param_bad_value", f"{name} type {m.param_type}")
            self._send_param(PARAMS.index(p))  # PX4 answers with the unchanged value
            return False
        p.set(self.ap, value)
        log.info("param %s = %s", name, value)
        self._send_param(PARAMS.index(p))
        return True

    def _on_ping(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        """A PING request (target 0/0) is answered to its sender (PX4 handle_message_ping)."""
        if m.target_system == 0 and m.target_component == 0:
            self._send(self.mav.ping_encode(m.time_usec, m.seq, src[0], src[1]))
            return True
        return False

    def _on_timesync(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        if m.tc1 == 0:
            self._send(self.mav.timesync_encode(now * 1000, m.ts1))
            return True
        if m.tc1 > 0:
            self.timesync.update(now, m.tc1, m.ts1)
            return True
        self._count("timesync_invalid", f"tc1={m.tc1}")
        return False

    def _on_odometry(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        t_us = self.timesync.sync_stamp(m.time_usec, now)
        p = np.array([m.x, m.y, m.z], dtype=float)
        cov = list(m.pose_covariance)
        naive = m.estimator_type == mav.MAV_ESTIMATOR_TYPE_NAIVE
        pos = np.full(3, np.nan)
        pos_var = None
        if np.all(np.isfinite(p)):
            if m.frame_id in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
                pos = p
                pv = [cov[0], cov[6], cov[11]]
            elif m.frame_id == mav.MAV_FRAME_LOCAL_ENU:
                pos = np.array([p[1], p[0], -p[2]])
                pv = [cov[6], cov[0], cov[11]]
            elif m.frame_id == mav.MAV_FRAME_LOCAL_FLU:
                pos = np.array([p[0], -p[1], -p[2]])
                pv = [cov[0], cov[6], cov[11]]
            else:
                self._count("odometry_bad_frame", f"frame_id {m.frame_id}")
                pv = []
            if pv and not naive and all(math.isfinite(v) for v in pv):
                pos_var = np.array(pv)
        q = np.array(m.q, dtype=float)
        yaw_var = None
        if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
            q = q / np.linalg.norm(q)
            if not naive and math.isfinite(cov[20]):
                yaw_var = float(cov[20])
            qv: np.ndarray | None = q
        else:
            qv = None
        if qv is None and not np.any(np.isfinite(pos)):
            self._count("odometry_empty", "neither a finite position nor attitude")
            return False
        vel, vel_frame, vel_var = self._odometry_velocity(m, naive)
        s = VisionSample(
            t_us, pos, qv, pos_var, yaw_var, int(m.quality), int(m.reset_counter),
            vel=vel, vel_frame=vel_frame, vel_var=vel_var,
        )  # fmt: skip
        if m.estimator_type in _VISION_TYPES:
            self.last_vision = s
            self.ap.push_vision(s)
            return True
        if m.estimator_type == mav.MAV_ESTIMATOR_TYPE_MOCAP:
            self.counters["odometry_mocap"] += 1
            self.mocap.append(s)
            del self.mocap[:-100]
            return True
        self._count("odometry_unsupported_estimator", f"estimator_type {m.estimator_type}")
        return False

    def _odometry_velocity(self, m: Any, naive: bool) -> tuple[np.ndarray | None, str, np.ndarray | None]:
        """Velocity by child_frame_id, as PX4.

        LOCAL_NED/FRD as is, ENU/FLU converted, BODY_FRD (and the deprecated BODY_NED /
        BODY_OFFSET_NED) in body axes; other frames dropped (counted).
        """
        v = np.array([m.vx, m.vy, m.vz], dtype=float)
        if not np.all(np.isfinite(v)):
            return None, "local", None
        cv = list(m.velocity_covariance)
        var = [cv[0], cv[6], cv[11]]
        cf = m.child_frame_id
        if cf in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
            out, frame = v, "local"
        elif cf == mav.MAV_FRAME_LOCAL_ENU:
            out, frame, var = np.array([v[1], v[0], -v[2]]), "local", [cv[6], cv[0], cv[11]]
        elif cf == mav.MAV_FRAME_LOCAL_FLU:
            out, frame = np.array([v[0], -v[1], -v[2]]), "local"
        elif cf in (mav.MAV_FRAME_BODY_FRD, mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED):
            out, frame = v, "body"
        else:
            self._count("odometry_bad_child_frame", f"child_frame_id {cf}")
            return None, "local", None
        vv = np.array(var) if not naive and all(math.isfinite(x) for x in var) else None
        return out, frame, vv

    def _on_vision_position_estimate(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        t_us = self.timesync.sync_stamp(m.usec, now)
        p = np.array([m.x, m.y, m.z], dtype=float)
        cov = list(m.covariance)
        pos_var = np.array([cov[0], cov[6], cov[11]]) if _finite(cov[0], cov[6], cov[11]) else None
        yaw_var = float(cov[20]) if math.isfinite(cov[20]) else None
        q = q_from_euler(m.roll, m.pitch, m.yaw) if _finite(m.roll, m.pitch, m.yaw) else None
        if not np.all(np.isfinite(p)):
            p = np.full(3, np.nan)
        s = VisionSample(
            t_us, p, q, pos_var, yaw_var, 0, int(m.reset_counter), source="vision_position_estimate"
        )
        self.last_vision = s
        self.ap.push_vision(s)
        return True

    def _on_set_position_target_local_ned(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        mask = m.type_mask
        frame = m.coordinate_frame
        if frame not in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD, mav.MAV_FRAME_BODY_NED):
            self._count("setpoint_bad_frame", f"coordinate_frame {frame}")
            return False

        def pick(vals: tuple[float, float, float], bits: tuple[int, int, int]) -> np.ndarray:
            return np.array(
                [
                    v if not (mask & b) and math.isfinite(v) else np.nan
                    for v, b in zip(vals, bits, strict=True)
                ]
            )

        pos = pick((m.x, m.y, m.z), (1, 2, 4))
        vel = pick((m.vx, m.vy, m.vz), (8, 16, 32))
        acc = pick((m.afx, m.afy, m.afz), (64, 128, 256)) if not mask & 512 else np.full(3, np.nan)
        yaw = m.yaw if not mask & 1024 and math.isfinite(m.yaw) else math.nan
        yaw_rate = m.yaw_rate if not mask & 2048 and math.isfinite(m.yaw_rate) else math.nan
        if frame == mav.MAV_FRAME_BODY_NED:  # velocity/acceleration in a yaw-rotated frame
            c = unit_quat_to_rot(
                np.array([math.cos(yaw_of(self.ap.ekf.x.q) / 2), 0, 0, math.sin(yaw_of(self.ap.ekf.x.q) / 2)])
            )
            vel = c @ vel if np.all(np.isfinite(vel)) else vel
            acc = c @ acc if np.all(np.isfinite(acc)) else acc
            pos = np.full(3, np.nan)
        if not (np.any(np.isfinite(pos)) or np.any(np.isfinite(vel)) or np.any(np.isfinite(acc))):
            self._count("setpoint_empty", f"type_mask {mask}")
            return False
        self.ap.set_offboard_setpoint(Setpoint(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate))
        return True

    def _on_command_long(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        cmd = m.command
        res = self._command(cmd, [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7])
        if res.reason:
            key = f"command.{cmd}.{res.result}"
            if key not in self._logged:
                self._logged.add(key)
                log.info("command %d -> result %d: %s (repeats not logged)", cmd, res.result, res.reason)
        self._send(self.mav.command_ack_encode(cmd, res.result, 0, 0, src[0], src[1]))
        return res.result == MAV_RESULT_ACCEPTED

    def _on_command_int(self, m: Any, now: int, src: tuple[int, int]) -> bool:
        """COMMAND_INT: the same commands (x, y are integers, z a float) and the same ACK."""
        res = self._command(m.command, [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z])
        self._send(self.mav.command_ack_encode(m.command, res.result, 0, 0, src[0], src[1]))
        return res.result == MAV_RESULT_ACCEPTED

    def _command(self, cmd: int, p: list[float]) -> CommandResult:
        ap = self.ap
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if not _int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return CommandResult(MAV_RESULT_DENIED, "only custom (PX4) modes are supported")
            nav = NavState.from_px4(_int(p[1]), _int(p[2]))
            if nav is None:
                return CommandResult(MAV_RESULT_DENIED, f"mode {_int(p[1])}/{_int(p[2])} not simulated")
            return ap.set_mode(nav)
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            return ap.arm(p[0] > 0.5, force=_int(p[1]) == FORCE_MAGIC)
        if cmd == mav.MAV_CMD_NAV_LAND:
            return ap.land()
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff()
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _ID_STREAMS.get(_int(p[0]))
            if name is None:
                return CommandResult(MAV_RESULT_DENIED, f"message {_int(p[0])} not streamed")
            interval = p[1] if math.isfinite(p[1]) else 0.0
            if interval < 0:
                self.rates[name] = 0.0
            elif interval == 0:
                self.rates[name] = float(self.cfg.stream_rates_hz.get(name, 0.0))
            else:
                self.rates[name] = 1e6 / interval
            self._next_due.pop(name, None)
            return CommandResult(MAV_RESULT_ACCEPTED)
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            mid = _int(p[0])
            if mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._send_autopilot_version()
                return CommandResult(MAV_RESULT_ACCEPTED)
            if mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
                self._send_home_position()
                return CommandResult(MAV_RESULT_ACCEPTED)
            name = _ID_STREAMS.get(mid)
            if name is None:
                return CommandResult(MAV_RESULT_DENIED, f"message {mid} not available")
            self._emit(name, self.ap.time_us())
            return CommandResult(MAV_RESULT_ACCEPTED)
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_autopilot_version()
            return CommandResult(MAV_RESULT_ACCEPTED)
        return CommandResult(MAV_RESULT_UNSUPPORTED, f"command {cmd} not simulated")

    # -- output --------------------------------------------------------------------------

    def poll_outgoing(self, now_us: int | None = None) -> list[bytes]:
        """Replies queued since the last call plus every stream that is due; one message each."""
        now = self._now(now_us)
        for name, hz in self.rates.items():
            if hz <= 0:
                continue
            period = round(1e6 / hz)
            due = self._next_due.get(name)
            if due is None or now >= due:
                self._emit(name, now)
                self._next_due[name] = now + period if due is None or now - due > period else due + period
        self._tx_statustext()
        out, self._out = self._out, []
        return out

    def _tx_statustext(self) -> None:
        """Commander events (arming, mode changes, failsafes, landing) as STATUSTEXT, as PX4 does."""
        items = self.ap.events.items
        if self._events_seen > len(items):  # the bounded log was trimmed
            self._events_seen = max(0, len(items) - 10)
        for _, text in items[self._events_seen :]:
            lowered = text.lower()
            severity = mav.MAV_SEVERITY_INFO
            if "lost" in lowered or "invalid" in lowered or "descend" in lowered:
                severity = mav.MAV_SEVERITY_CRITICAL
            self._send(self.mav.statustext_encode(severity, text[:50].encode()))
        self._events_seen = len(items)

    def _emit(self, name: str, now: int) -> None:
        getattr(self, f"_tx_{name.lower()}")(now)

    def _base_mode(self) -> int:
        st = self.ap.status()
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if st["mode"] in ("HOLD", "TAKEOFF", "LAND", "DESCEND"):
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
        elif st["mode"] == "OFFBOARD":
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if st["armed"]:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def _tx_heartbeat(self, now: int) -> None:
        ap = self.ap
        status = mav.MAV_STATE_STANDBY
        if ap.armed:
            status = mav.MAV_STATE_CRITICAL if ap.failsafe else mav.MAV_STATE_ACTIVE
        self._send(
            self.mav.heartbeat_encode(
                ap.vp.mav_type, mav.MAV_AUTOPILOT_PX4, self._base_mode(), ap.nav.custom_mode, status, 3
            )
        )

    def _tx_timesync(self, now: int) -> None:
        self._send(self.mav.timesync_encode(0, now * 1000))

    def _tx_attitude_quaternion(self, now: int) -> None:
        x = self.ap.ekf.x
        w = self._rates()
        self._send(
            self.mav.attitude_quaternion_encode(
                now // 1000, *[float(v) for v in x.q], *w, [0.0, 0.0, 0.0, 0.0]
            )
        )

    def _tx_attitude(self, now: int) -> None:
        r, p, y = euler_of(self.ap.ekf.x.q)
        self._send(self.mav.attitude_encode(now // 1000, r, p, y, *self._rates()))

    def _rates(self) -> list[float]:
        imu = self.ap.last_imu
        if imu is None:
            return [0.0, 0.0, 0.0]
        return [float(v) for v in imu.gyro - self.ap.ekf.x.bg]

    def _tx_local_position_ned(self, now: int) -> None:
        x = self.ap.ekf.x
        self._send(
            self.mav.local_position_ned_encode(
                now // 1000, *[float(v) for v in x.p], *[float(v) for v in x.v]
            )
        )

    def _tx_odometry(self, now: int) -> None:
        if self.ap.stored_params.get("MAV_ODOM_LP", 0) == 1:
            self._tx_odometry_loopback()
            return
        e = self.ap.ekf
        x = e.x
        if self.cfg.odometry_velocity_frame == "body_frd":
            child, vel = mav.MAV_FRAME_BODY_FRD, unit_quat_to_rot(x.q).T @ x.v
        else:
            child, vel = mav.MAV_FRAME_LOCAL_NED, x.v
        d = np.diag(e.P)
        pose_cov = [math.nan] * 21
        vel_cov = [math.nan] * 21
        for k, i in zip((0, 6, 11, 15, 18, 20), range(6), strict=True):
            pose_cov[k] = float(d[[0, 1, 2, 6, 7, 8][i]])
        for k, i in zip((0, 6, 11), range(3), strict=True):
            vel_cov[k] = float(d[3 + i])
        self._send(
            self.mav.odometry_encode(
                e.t_us,  # timestamp_sample: the IMU time of the estimate
                mav.MAV_FRAME_LOCAL_NED,
                child,
                *[float(v) for v in x.p],
                [float(v) for v in x.q],
                *[float(v) for v in vel],
                *self._rates(),
                pose_cov,
                vel_cov,
                e.pos_reset_count % 256,
                mav.MAV_ESTIMATOR_TYPE_AUTOPILOT,
                100 if e.pos_valid() else 0,
            )
        )

    def _tx_odometry_loopback(self) -> None:
        """MAV_ODOM_LP = 1: PX4 streams the vision odometry it received (estimator VISION)."""
        s = self.last_vision
        if s is None or self._looped_back is s:
            return
        self._looped_back = s
        nan = math.nan
        q = [float(v) for v in s.q] if s.q is not None else [nan] * 4
        self._send(
            self.mav.odometry_encode(
                s.t_us, mav.MAV_FRAME_LOCAL_FRD, mav.MAV_FRAME_BODY_FRD, *[float(v) for v in s.p], q,
                nan, nan, nan, nan, nan, nan, [nan] * 21, [nan] * 21, s.reset_counter % 256,
                mav.MAV_ESTIMATOR_TYPE_VISION, s.quality,
            )
        )  # fmt: skip

    def _tx_highres_imu(self, now: int) -> None:
        imu = self.ap.last_imu
        if imu is None:
            return
        a, g = imu.accel, imu.gyro
        self._send(
            self.mav.highres_imu_encode(
                imu.t_us,
                float(a[0]),
                float(a[1]),
                float(a[2]),
                float(g[0]),
                float(g[1]),
                float(g[2]),
                0.0,
                0.0,
                0.0,
                1013.25,
                0.0,
                0.0,
                25.0,
                0b111111,
                0,
            )
        )

    def _tx_extended_sys_state(self, now: int) -> None:
        ap = self.ap
        if ap.landed:
            landed = mav.MAV_LANDED_STATE_ON_GROUND
        elif ap.nav in (NavState.LAND, NavState.DESCEND):
            landed = mav.MAV_LANDED_STATE_LANDING
        elif ap.nav is NavState.TAKEOFF:
            landed = mav.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mav.MAV_LANDED_STATE_IN_AIR
        self._send(self.mav.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, landed))

    def _tx_sys_status(self, now: int) -> None:
        sensors = (
            mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        )
        health = sensors if self.ap.ekf.pos_valid() else sensors & ~mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        self._send(
            self.mav.sys_status_encode(sensors, sensors, health, 200, 16000, -1, 100, 0, 0, 0, 0, 0, 0)
        )

    def _send_home_position(self) -> None:
        """HOME_POSITION: the local home (where the vehicle armed), no global origin (indoors)."""
        h = self.ap.home
        self._send(
            self.mav.home_position_encode(
                0,
                0,
                0,
                float(h[0]),
                float(h[1]),
                float(h[2]),
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                self.ap.time_us(),
            )
        )

    def _send_autopilot_version(self) -> None:
        caps = (
            mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        )
        self._send(
            self.mav.autopilot_version_encode(
                caps, 0x010F0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 1, [0] * 18
            )
        )
