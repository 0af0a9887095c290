"""BridgeCore: tagvio messages <-> MAVLink bytes for a PX4 autopilot, without owning a socket.

The core API (the same object runs live in ``service.py`` and in-process in lockstep):

    core = BridgeCore(config, clock)               # clock: tagvio.clock.WallClock | SimClock
    out: list[bytes] = core.on_vision_pose(msg)    # VisionPose -> ODOMETRY (or [] if dropped)
    out: list[bytes] = core.on_setpoint(msg)       # Setpoint -> SET_POSITION_TARGET_LOCAL_NED (+ commands)
    pub: list[dict]  = core.receive(data)          # MAVLink bytes in -> tagvio messages (Odometry)
    out: list[bytes] = core.take_outgoing()        # replies queued by receive() (TIMESYNC answers)
    out: list[bytes] = core.tick()                 # call >= 50 Hz: heartbeats, TIMESYNC requests,
                                                   # setpoint stream, offboard handshake, link watchdog
                                                   # (tick() also returns what take_outgoing() would)

Each ``bytes`` item is one complete MAVLink 2 packet (one UDP datagram). ``receive(data,
datagram=True)`` treats ``data`` as one datagram: a packet cut short at its end is counted
(``mav_truncated``) and discarded so that it cannot swallow the next datagram; pass
``datagram=False`` for a byte stream (serial), where a packet may span two reads.

Every message dict returned by ``receive`` carries its ``schema``; the only one today is
``tagvio.Odometry/1`` (publish it on ``keys.ekf_odometry(v)``).

State is per MAVLink component, keyed by (sysid, compid). The core binds to one autopilot
(``target_system``, or the first autopilot HEARTBEAT when 0), talks as sysid = that
autopilot's, compid 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY), and ignores (counts) traffic
of every other system. Counters, rates and latencies go to a ``tagvio.health.HealthStats``.

Fast start (a bridge restarted mid-flight must feed EKF2 again within a fraction of a second):
- Bind: PX4 sends HEARTBEAT at only 1 Hz but streams telemetry at 10-100 Hz, so the core also
  binds on the first autopilot-only message (``AUTOPILOT_TELEMETRY``: attitude, position,
  ODOMETRY, IMU, SYS_STATUS, ...) from ``target_component`` (and ``target_system``, any when 0)
  of a component it has never seen (``telemetry_bind`` counted). A component seen before, e.g.
  one whose link timed out, re-binds only on a HEARTBEAT, so a dying link cannot flap. A later
  HEARTBEAT of that component saying MAV_AUTOPILOT_INVALID unbinds it (``link_unbound``). The
  watchdog counts ``link_timeout_s`` from the last HEARTBEAT or from the binding, if later.
- Timesync: while the estimate is not trusted (not converged: start, link loss, a detected
  clock jump; or a jump suspected: high-deviation samples pending) TIMESYNC requests go out at
  ``timesync_burst_hz`` (100 Hz: converged in ~0.1 s, a jump confirmed in ~50 ms) instead of
  ``timesync_hz`` (NTP's "iburst").
- No mis-stamped poses: with ``time_domain`` autopilot, PX4 still holds the offset it learnt
  from the previous bridge instance (which answered its TIMESYNC in the autopilot clock), so a
  UNIX-stamped pose is off by the whole offset and rejected (or, for a small clock step, fused
  at the wrong time). While the estimate is not trusted, VisionPose is dropped
  (``vo_dropped.unsynced`` / ``vo_dropped.jump_suspected``) for at most ``timesync_wait_s``
  from when it stopped being trusted (link up, first suspicious sample); after that poses go
  out UNIX-stamped (``vo_sent_unsynced``), for an autopilot that never answers TIMESYNC and
  stamps by arrival — but never to an autopilot this bridge has answered TIMESYNC before: its
  filter holds our presented clock, so a UNIX stamp would be 1.7e9 s off (seen on PX4 SITL
  over a lossy link: a watchdog trip, then UNIX-stamped poses, and EKF2 stopped fusing); those
  poses stay held until the estimate is trusted again. PX4's TIMESYNC requests are not
  answered meanwhile either.
- A step of our own wall clock (an NTP/chrony step) is seen at once, as a change of
  wall - monotonic time (``clock_step``): timesync restarts right away instead of ~0.1 s
  later on the first answer that disagrees, so no pose goes out stamped in the stepped clock.

pymavlink is used only as a codec here (``MAVLink(file=None)``: ``pack`` / ``parse_buffer``);
no I/O, no time read except through ``clock``.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from services.px4bridge.convert import VARIANCE_INDICES, body_velocity, map_velocity, pose_covariance_urt
from services.px4bridge.offboard import AutopilotView, Command
from services.px4bridge.rules import BridgeRules
from tagvio.wire import header

log = logging.getLogger("tagvio.px4bridge")

NAN = math.nan
PX4_CUSTOM_MAIN_MODE_SHIFT = 16
_SETPOINT_FRAME = mavlink.MAV_FRAME_LOCAL_NED
_IGNORE_V = 8 | 16 | 32
_IGNORE_A = 64 | 128 | 256
_IGNORE_YAW_RATE = 2048
_LOOPBACK_TYPES = (
    mavlink.MAV_ESTIMATOR_TYPE_VISION,
    mavlink.MAV_ESTIMATOR_TYPE_VIO,
    mavlink.MAV_ESTIMATOR_TYPE_MOCAP,
)
AUTOPILOT_TELEMETRY = frozenset(
    {
        "ATTITUDE_QUATERNION",
        "ATTITUDE",
        "LOCAL_POSITION_NED",
        "ODOMETRY",
        "HIGHRES_IMU",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
    }
)
"""Messages only an autopilot streams (PX4: 10-100 Hz on the onboard link): enough to bind."""


@dataclass
class Component:
    """What we know of one MAVLink component (sysid, compid)."""

    sysid: int
    compid: int
    last_heartbeat: float = -math.inf
    mav_type: int = 0
    autopilot: int = mavlink.MAV_AUTOPILOT_INVALID
    base_mode: int = 0
    custom_mode: int = 0
    messages: int = 0

    @property
    def armed(self) -> bool:
        """HEARTBEAT base_mode has MAV_MODE_FLAG_SAFETY_ARMED."""
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def px4_main_mode(self) -> int:
        """PX4 custom main mode (6 = OFFBOARD) from custom_mode bits 16..23."""
        return (self.custom_mode >> PX4_CUSTOM_MAIN_MODE_SHIFT) & 0xFF


class BridgeCore(BridgeRules):
    """See the module docstring for the API; one instance per autopilot link (rules.py: the shared rules)."""

    def _setup(self) -> None:
        config = self.config
        self._sysid = config.source_system or config.target_system or 1
        self._mav = mavlink.MAVLink(None, srcSystem=self._sysid, srcComponent=config.source_component)
        self._rx = mavlink.MAVLink(None, srcSystem=self._sysid, srcComponent=config.source_component)
        self._rx.robust_parsing = True
        self.components: dict[tuple[int, int], Component] = {}
        self._ts_pending: OrderedDict[int, None] = OrderedDict()
        self._outbox: list[bytes] = []
        self._next_heartbeat = -math.inf
        self._timesync_due = -math.inf
        self._next_setpoint = -math.inf
        self._last_attitude: tuple[int, list[float]] | None = None
        self._last_odometry_rx = -math.inf
        self._odom_seq = 0
        self._link_since = -math.inf

    # -- small helpers ----------------------------------------------------------------

    def _pack(self, msg: Any) -> bytes:
        data = bytes(msg.pack(self._mav))
        self.stats.count("mav_tx")
        return data

    def take_outgoing(self) -> list[bytes]:
        """Packets queued by receive() (TIMESYNC answers, command resends); empties the queue."""
        out, self._outbox = self._outbox, []
        return out

    def _presented_now_ns(self) -> int | None:
        """The clock we answer TIMESYNC with (see Config.time_domain)."""
        now = self.clock.now_ns()
        if self.config.time_domain == "companion":
            return now
        return self.to_autopilot_ns(now) if self.timesync_trusted else None

    def _forget_probes(self) -> None:
        self._ts_pending.clear()

    # -- Zenoh side ----------------------------------------------------------------------

    def on_vision_pose(self, msg: dict[str, Any]) -> list[bytes]:
        """One VisionPose -> one ODOMETRY packet, or [] when it is dropped (counted, logged once)."""
        pose = self._admit_pose(msg)
        if pose is None:
            return []
        p, q = pose.p, pose.q
        urt = pose_covariance_urt(pose.cov, q)
        v_body = body_velocity(msg.get("v"), q) if self.config.send_velocity else None
        time_usec = self._sample_time_us(pose.stamp_ns)
        frame = mavlink.MAV_FRAME_LOCAL_NED if self.config.north_aligned else mavlink.MAV_FRAME_LOCAL_FRD
        vel = v_body if v_body is not None else [NAN, NAN, NAN]
        pkt = self._mav.odometry_encode(
            time_usec,
            frame,
            mavlink.MAV_FRAME_BODY_FRD,
            p[0],
            p[1],
            p[2],
            q,
            vel[0],
            vel[1],
            vel[2],
            NAN,
            NAN,
            NAN,
            urt,
            [NAN] + [0.0] * 20,
            int(msg.get("reset_counter", 0)),
            mavlink.MAV_ESTIMATOR_TYPE_VISION,
            int(msg["quality"]),
        )
        data = self._pack(pkt)
        self._pose_sent(pose)
        return [data]

    def on_setpoint(self, msg: dict[str, Any]) -> list[bytes]:
        """Store the newest Setpoint; returns its SET_POSITION_TARGET_LOCAL_NED right away (if linked)."""
        if not self._accept_setpoint(msg):
            return []
        out = self._offboard_step(self.clock.monotonic())
        if self.autopilot is not None and self.link_up and self._streaming():
            out.append(self._setpoint_packet())
            self._offboard.streamed_one()
            self._next_setpoint = self.clock.monotonic() + 1.0 / self.config.setpoint_hz
        return out

    # -- MAVLink side ----------------------------------------------------------------------

    def receive(self, data: bytes, *, datagram: bool = True) -> list[dict[str, Any]]:
        """Parse MAVLink bytes; returns tagvio messages to publish. Replies go to take_outgoing()."""
        try:
            msgs = self._rx.parse_buffer(data) or []
        except mavlink.MAVError as err:  # robust_parsing makes this rare (a bad length field)
            msgs = []
            self.stats.count("mav_bad")
            self._once("mav.error", "px4bridge: undecodable MAVLink: %s", err)
        if datagram and self._rx.buf_len() > 0:
            self.stats.count("mav_truncated")
            self._once("mav.truncated", "px4bridge: truncated MAVLink packet discarded")
            self._rx.buf = bytearray()
            self._rx.buf_index = 0
            self._rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        out: list[dict[str, Any]] = []
        for m in msgs:
            out.extend(self._handle(m))
        return out

    def _handle(self, m: Any) -> list[dict[str, Any]]:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.stats.count("mav_bad")
            self._once("mav.bad", "px4bridge: bad MAVLink data (%s)", getattr(m, "reason", "?"))
            return []
        if mtype.startswith("UNKNOWN_"):  # an id outside common.xml: its CRC cannot be checked
            self.stats.count("mav_unknown")
            return []
        sysid, compid = m.get_srcSystem(), m.get_srcComponent()
        self.stats.count("mav_rx")
        now = self.clock.monotonic()
        if mtype == "HEARTBEAT":
            self._on_heartbeat(m, sysid, compid, now)
        elif self.autopilot is None and mtype in AUTOPILOT_TELEMETRY:
            self._on_unbound_telemetry(sysid, compid, now)
        if self.autopilot is None:
            self.stats.count("mav_unbound")
            return []
        if sysid != self.autopilot[0]:
            self.stats.count("mav_foreign")
            self._once("mav.foreign", "px4bridge: ignoring MAVLink from system %d", sysid)
            return []
        if compid != self.autopilot[1]:
            self.stats.count("mav_other_component")
            return []
        self.components[(sysid, compid)].messages += 1
        if mtype == "TIMESYNC":
            self._on_timesync(m)
        elif mtype == "COMMAND_ACK":
            self._on_command_ack(m)
        elif mtype == "ODOMETRY":
            return self._on_odometry(m, now)
        elif mtype == "ATTITUDE_QUATERNION":
            self._last_attitude = (int(m.time_boot_ms), [m.q1, m.q2, m.q3, m.q4])
        elif mtype == "LOCAL_POSITION_NED":
            return self._on_local_position(m, now)
        return []

    def _on_heartbeat(self, m: Any, sysid: int, compid: int, now: float) -> None:
        comp = self.components.setdefault((sysid, compid), Component(sysid, compid))
        comp.last_heartbeat = now
        comp.mav_type, comp.autopilot = int(m.type), int(m.autopilot)
        comp.base_mode, comp.custom_mode = int(m.base_mode), int(m.custom_mode)
        is_autopilot = comp.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        if self.autopilot == (sysid, compid) and not is_autopilot:
            # bound on telemetry, but the HEARTBEAT says this is no autopilot
            self.stats.count("link_unbound")
            log.warning("px4bridge: %d/%d says MAV_AUTOPILOT_INVALID: unbound", sysid, compid)
            self._drop_link()
            self.autopilot = None
            return
        if self.autopilot is None and is_autopilot and self._wanted(sysid, compid):
            self._bind(sysid, compid, "HEARTBEAT")
        if self.autopilot == (sysid, compid) and not self.link_up:
            self._set_link_up(now)

    def _wanted(self, sysid: int, compid: int) -> bool:
        return self.config.target_system in (0, sysid) and compid == self.config.target_component

    def _on_unbound_telemetry(self, sysid: int, compid: int, now: float) -> None:
        """Bind on autopilot-only telemetry, once per component (a timed-out one needs a HEARTBEAT)."""
        if (sysid, compid) in self.components or not self._wanted(sysid, compid):
            return
        self.components[(sysid, compid)] = Component(sysid, compid)
        self.stats.count("telemetry_bind")
        self._bind(sysid, compid, "telemetry")
        self._set_link_up(now)

    def _bind(self, sysid: int, compid: int, via: str) -> None:
        self.autopilot = (sysid, compid)
        if not self.config.source_system:
            self._sysid = sysid
            self._mav.srcSystem = sysid
        log.info("px4bridge: bound to autopilot sysid %d compid %d (on its %s)", sysid, compid, via)

    def _set_link_up(self, now: float) -> None:
        self.link_up = True
        self._link_since = now
        self._link_came_up()
        self.stats.count("link_up")
        log.info("px4bridge: autopilot link up (sysid %d)", self._sysid)

    def _on_timesync(self, m: Any) -> None:
        tc1, ts1 = int(m.tc1), int(m.ts1)
        if tc1 == 0:  # a request from the autopilot: answer with our presented clock
            now = self._presented_now_ns()
            if now is None:
                self.stats.count("timesync_unanswered")
                return
            self._outbox.append(self._pack(self._mav.timesync_encode(now, ts1)))
            self.stats.count("timesync_answered")
            self._answered_on_link += 1
            if self.autopilot is not None:
                self._answered.add(self.autopilot)
            return
        if ts1 not in self._ts_pending:  # an answer to someone else's request (PX4 broadcasts)
            self.stats.count("timesync_not_ours")
            return
        del self._ts_pending[ts1]
        self._timesync_sample(ts1, tc1, self.clock.now_ns())

    def _on_command_ack(self, m: Any) -> None:
        tgt_sys = getattr(m, "target_system", 0)
        tgt_comp = getattr(m, "target_component", 0)
        if tgt_sys not in (0, self._sysid) or tgt_comp not in (0, self.config.source_component):
            return
        if not self._offboard.on_ack(int(m.command), int(m.result), self.clock.monotonic()):
            self.stats.count("command_ack_unexpected")

    def _stamp_from_autopilot_us(self, t_us: int) -> int:
        local = self.timesync.to_local(t_us * 1000) if self.timesync.converged else None
        return local if local is not None and local > 0 else self.clock.now_ns()

    def _odometry_msg(self, stamp_ns: int, time_usec: int, p: list[float], q: list[float]) -> dict[str, Any]:
        self._odom_seq += 1
        msg = header("tagvio.Odometry/1", stamp_ns=stamp_ns, seq=self._odom_seq, source=self.source)
        msg.update(frame="ned" if self.config.north_aligned else "local_frd", p=p, q=q, time_usec=time_usec)
        return msg

    def _on_odometry(self, m: Any, now: float) -> list[dict[str, Any]]:
        if int(m.estimator_type) in _LOOPBACK_TYPES:  # MAV_ODOM_LP=1 echoes our own vision back
            self.stats.count("ekf_loopback_ignored")
            self._once("ekf.loopback", "px4bridge: ODOMETRY loopback (MAV_ODOM_LP=1) ignored, not the EKF")
            return []
        p = [float(m.x), float(m.y), float(m.z)]
        q = [float(x) for x in m.q]
        if not all(math.isfinite(x) for x in p + q) or abs(math.sqrt(sum(x * x for x in q)) - 1) > 0.05:
            self.stats.count("ekf_invalid")
            return []
        self._last_odometry_rx = now
        if not self.config.publish_ekf:
            return []
        v = [float(m.vx), float(m.vy), float(m.vz)]
        if int(m.child_frame_id) in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED):
            v = map_velocity(v, q)
        v = [x if math.isfinite(x) else NAN for x in v]
        cov = [float(x) for x in m.pose_covariance]
        var = [NAN] * 6 if not math.isfinite(cov[0]) else [cov[i] for i in VARIANCE_INDICES]
        var = [x if math.isfinite(x) else NAN for x in var]
        msg = self._odometry_msg(self._stamp_from_autopilot_us(int(m.time_usec)), int(m.time_usec), p, q)
        msg.update(v=v, pose_var=var)
        self.stats.tick("ekf_out")
        return [msg]

    def _on_local_position(self, m: Any, now: float) -> list[dict[str, Any]]:
        if not self.config.publish_ekf or now - self._last_odometry_rx < 1.0 or self._last_attitude is None:
            return []
        t_att, q = self._last_attitude
        if abs(int(m.time_boot_ms) - t_att) > 100:
            return []
        p = [float(m.x), float(m.y), float(m.z)]
        v = [float(m.vx), float(m.vy), float(m.vz)]
        if not all(math.isfinite(x) for x in p + q):
            self.stats.count("ekf_invalid")
            return []
        t_us = int(m.time_boot_ms) * 1000
        msg = self._odometry_msg(self._stamp_from_autopilot_us(t_us), t_us, p, [float(x) for x in q])
        msg.update(v=[x if math.isfinite(x) else NAN for x in v])
        self.stats.tick("ekf_out")
        return [msg]

    # -- periodic ------------------------------------------------------------------------

    def tick(self) -> list[bytes]:
        """Periodic work; returns the packets to send now (call it after receive() and by next_due())."""
        now = self.clock.monotonic()
        out = self.take_outgoing()
        self._check_wall_clock()
        self._watchdog(now)
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0 / self.config.heartbeat_hz
            out.append(
                self._pack(
                    self._mav.heartbeat_encode(
                        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                        mavlink.MAV_AUTOPILOT_INVALID,
                        0,
                        0,
                        mavlink.MAV_STATE_ACTIVE,
                    )
                )
            )
        if self.autopilot is None or not self.link_up:
            return out
        period = self._timesync_period()
        due = self._timesync_due + period
        if now >= due:
            # keep the average rate whatever the tick granularity; a late tick does not catch up
            self._timesync_due = due if now - due < period else now
            ts1 = self.clock.now_ns()
            self._ts_pending[ts1] = None
            while len(self._ts_pending) > 64:
                self._ts_pending.popitem(last=False)
            out.append(self._pack(self._mav.timesync_encode(0, ts1)))
        out.extend(self._offboard_step(now))
        if self._streaming() and now >= self._next_setpoint:
            self._next_setpoint = now + 1.0 / self.config.setpoint_hz
            out.append(self._setpoint_packet())
            self._offboard.streamed_one()
        return out

    def next_due(self, now: float) -> float:
        """The monotonic time by which tick() has work: its earliest timer (``now`` when offboard acts).

        Heartbeat, timesync probe and the link watchdog are timers; a setpoint stream and the
        offboard handshake (its command retries) ask for ``now``, i.e. the loop's plain tick.
        The service sleeps on the link until then, so an EV-only bridge wakes ~20 times a
        second (timesync and its answers, heartbeats) instead of 100 (measured on this VM:
        each wake-up costs ~0.13 ms of CPU, a 100 Hz loop idles at 1.3 % of a core).
        """
        due = self._next_heartbeat
        if self.autopilot is None:
            return due
        last = max(self.components[self.autopilot].last_heartbeat, self._link_since)
        due = min(due, last + self.config.link_timeout_s)
        if not self.link_up:
            return due
        due = min(due, self._timesync_due + self._timesync_period())
        if self._setpoint is not None and (self._streaming() or self.config.offboard):
            return now
        return due

    def _watchdog(self, now: float) -> None:
        if self.autopilot is None:
            return
        quiet = now - max(self.components[self.autopilot].last_heartbeat, self._link_since)
        if self.link_up and quiet > self.config.link_timeout_s:
            self.stats.count("link_lost")
            log.warning("px4bridge: autopilot link lost (no HEARTBEAT for %.1f s)", quiet)
            self._drop_link()
            if self.config.target_system == 0:
                self.autopilot = None  # re-bind to whichever autopilot shows up next

    def _drop_link(self) -> None:
        """Link down: forget the timesync and the handshake (a new link starts from scratch)."""
        self._reset_link_state()

    # -- setpoints and the offboard handshake ------------------------------------------------

    def _setpoint_packet(self) -> bytes:
        sp = self._setpoint
        assert sp is not None
        mask = 0
        if not self.config.use_velocity:
            mask |= _IGNORE_V
        if not self.config.use_acceleration:
            mask |= _IGNORE_A
        if not self.config.use_yaw_rate:
            mask |= _IGNORE_YAW_RATE
        ap_now = self.to_autopilot_ns(self.clock.now_ns())
        boot_ms = min(max(0, (ap_now or 0) // 1_000_000), 0xFFFFFFFF)
        assert self.autopilot is not None
        self.stats.tick("setpoint_out")
        return self._pack(
            self._mav.set_position_target_local_ned_encode(
                boot_ms,
                self.autopilot[0],
                self.autopilot[1],
                _SETPOINT_FRAME,
                mask,
                *[float(x) for x in sp["p"]],
                *[float(x) for x in sp["v"]],
                *[float(x) for x in sp["a"]],
                float(sp["yaw"]),
                float(sp["yaw_rate"]),
            )
        )

    def _command(self, c: Command) -> bytes:
        assert self.autopilot is not None
        p = [*c.params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.stats.count(f"command_sent.{c.command}")
        return self._pack(
            self._mav.command_long_encode(self.autopilot[0], self.autopilot[1], c.command, c.confirmation, *p)
        )

    def _autopilot_view(self) -> AutopilotView:
        assert self.autopilot is not None
        comp = self.components[self.autopilot]
        return AutopilotView(armed=comp.armed, px4_main_mode=comp.px4_main_mode)

    def _offboard_step(self, now: float) -> list[bytes]:
        """The handshake's commands (rules.py) as COMMAND_LONGs."""
        return [self._command(c) for c in self._offboard_commands(now)]

    # -- status ------------------------------------------------------------------------------

    def health_state(self) -> tuple[str, str]:
        """(state, message) for Health: ok only with a live link and a converged timesync."""
        s = self.status()
        ts = (
            f"timesync offset {s['timesync_offset_ms']:.3f} ms rtt {s['timesync_rtt_ms']:.3f} ms"
            if s["timesync_converged"]
            else f"timesync not converged ({s['timesync_samples']} samples): PX4 uses arrival time"
        )
        if self.autopilot is None:
            if self.stats.counter("link_lost") == 0:
                return "starting", "no autopilot heartbeat yet"
            return "degraded", "autopilot link lost (no heartbeat)"
        if not self.link_up:
            return "degraded", "autopilot link lost"
        msg = f"autopilot {s['autopilot'][0]}/{s['autopilot'][1]}; {ts}; offboard {s['offboard']}"
        return ("ok" if s["timesync_converged"] else "degraded"), msg
