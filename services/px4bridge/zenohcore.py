"""ZenohCore: tagvio messages <-> PX4's own Zenoh/uORB topics (px4_msgs CDR), without owning a session.

The ``zenoh`` transport of px4bridge (``transport: zenoh``). PX4 v1.17's Zenoh module joins our
Zenoh router and maps uORB topics to rmw_zenoh keys (tagvio/px4msgs.py); this core speaks them
with the same rules as the MAVLink core (rules.py: admission, counters, timesync trust, the
offboard handshake):

    core = ZenohCore(config, clock)                  # clock: tagvio.clock.WallClock | SimClock
    out: list[tuple[str, bytes]] = core.on_vision_pose(msg)   # -> /fmu/in/vehicle_visual_odometry
    out = core.on_setpoint(msg)                      # -> offboard_control_mode + trajectory_setpoint (+ vehicle_command)
    pub: list[dict] = core.receive(topic, payload)   # a /fmu/out topic's sample -> tagvio messages (Odometry)
    out = core.tick()                                # call >= 50 Hz: timesync probes, setpoint stream,
                                                     # handshake, link watchdog
    core.subscriptions()                             # {key: topic} to subscribe

Each ``(key, payload)`` is one Zenoh put. PX4 must subscribe and publish the topics of
:data:`PX4_SUBSCRIBES` / :data:`PX4_PUBLISHES` (its working dir's ``zenoh/sub.csv`` and
``pub.csv``; ``tagvio px4 zenoh DIR`` writes them).

Time: PX4's subscriber overwrites ``timestamp`` with its own clock on arrival and EKF2 fuses at
``timestamp_sample``, which must already be in PX4's clock (nothing converts it, unlike
MAVLink's ODOMETRY.time_usec). The round trip that maps our clock into PX4's is an echo: we
publish an ``onboard_computer_status`` (its ``uptime`` field carries a probe number) and PX4
publishes it back on /fmu/out with ``timestamp`` = its clock at arrival. ts1 (our send), tc1 (PX4's
stamp), t3 (our receipt) bound the offset exactly as a MAVLink TIMESYNC does, so the same
:class:`TimesyncEstimator` (window, minimum filter, convergence, jump restart, crossing drop)
runs on them, at ``timesync_burst_hz`` until trusted, then ``timesync_hz``. PX4 v1.17 publishes
no ``timesync_status`` for Zenoh (it has no timesync of its own there). Unlike MAVLink, a pose
is never sent before the mapping is trusted (``vo_dropped.unsynced``, no ``timesync_wait_s``
fallback): PX4 would fuse a UNIX stamp as its own time.

PX4 also echoes the ``vehicle_visual_odometry`` it received: its ``timestamp`` (PX4's clock at
arrival) minus ``timestamp_sample`` is the capture -> uORB latency (Health ``e2e_px4``), and
minus our send time mapped into PX4's clock it is the one-way delivery (``px4_delivery``): never
below zero unless the mapping is wrong by more than that (a live check of it).
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from typing import Any

from services.px4bridge.convert import VARIANCE_INDICES, body_velocity, map_velocity, pose_covariance_urt
from services.px4bridge.offboard import PX4_MAIN_MODE_OFFBOARD, AutopilotView, Command
from services.px4bridge.rules import BridgeRules
from tagvio import px4msgs
from tagvio.wire import header

log = logging.getLogger("tagvio.px4bridge")

NAN = math.nan
PX4_SUBSCRIBES = {
    "vehicle_visual_odometry": "VehicleOdometry",
    "offboard_control_mode": "OffboardControlMode",
    "trajectory_setpoint": "TrajectorySetpoint",
    "vehicle_command": "VehicleCommand",
    "onboard_computer_status": "OnboardComputerStatus",
}
"""/fmu/in/<topic> -> uORB <topic>: what PX4 must subscribe (sub.csv lines)."""
PX4_PUBLISHES = {
    "vehicle_odometry": "VehicleOdometry",
    "vehicle_status": "VehicleStatus",
    "estimator_status_flags": "EstimatorStatusFlags",
    "vehicle_command_ack": "VehicleCommandAck",
    "onboard_computer_status": "OnboardComputerStatus",
    "vehicle_visual_odometry": "VehicleOdometry",
}
"""uORB <topic> -> /fmu/out/<topic>: what PX4 must publish (pub.csv lines); the last two are echoes."""
NAV_STATE_OFFBOARD = 14
ARMING_STATE_ARMED = 2
_VELOCITY_FRAME_MAP = {1: "map", 2: "map", 3: "body"}  # NED, FRD, BODY_FRD


class ZenohCore(BridgeRules):
    """See the module docstring; one instance per PX4."""

    def _setup(self) -> None:
        config = self.config
        d = config.zenoh_domain
        self._out_keys = {t: px4msgs.topic_key(f"/fmu/in/{t}", ty, d) for t, ty in PX4_SUBSCRIBES.items()}
        self._in_keys = {px4msgs.topic_key(f"/fmu/out/{t}", ty, d): t for t, ty in PX4_PUBLISHES.items()}
        self._limit = config.zenoh_payload_guard == "v1.17.0"
        self._status: Any = None
        self._last_rx = -math.inf
        self._probes: OrderedDict[int, int] = OrderedDict()  # probe number -> our send time (ns)
        self._probe_seq = 0
        self._timesync_due = -math.inf
        self._next_setpoint = -math.inf
        self._sent: OrderedDict[int, int] = OrderedDict()  # timestamp_sample us -> our send time (ns)
        self._odom_seq = 0

    # -- plumbing -------------------------------------------------------------------------

    def subscriptions(self) -> dict[str, str]:
        """Key -> /fmu/out topic name, for the service to subscribe."""
        return dict(self._in_keys)

    def _put(self, topic: str, msg: Any) -> tuple[str, bytes]:
        ty = PX4_SUBSCRIBES[topic]
        enc = px4msgs.encode(msg, limit=px4msgs.v117_limit(ty) if self._limit else None)
        if enc.cut:
            self.stats.count(f"px4_payload_cut.{topic}")
        self.stats.count("zenoh_tx")
        return self._out_keys[topic], enc.payload

    def _px4_now_us(self) -> int:
        mapped = self.to_autopilot_ns(self.clock.now_ns())
        return max(0, (mapped or 0) // 1000)

    def _forget_probes(self) -> None:
        self._probes.clear()

    def _hold_reason(self, mono: float) -> str | None:
        """Hold every pose until the mapping is trusted: PX4 would take a UNIX stamp as its own time."""
        if self.timesync_trusted:
            return None
        return "jump_suspected" if self.timesync.jump_suspected else "unsynced"

    # -- vision -> vehicle_visual_odometry ---------------------------------------------------

    def on_vision_pose(self, msg: dict[str, Any]) -> list[tuple[str, bytes]]:
        """One VisionPose -> one VehicleOdometry put, or [] when dropped (the shared rules)."""
        pose = self._admit_pose(msg)
        if pose is None:
            return []
        urt = pose_covariance_urt(pose.cov, pose.q)
        var = [urt[i] for i in VARIANCE_INDICES]
        v_body = body_velocity(msg.get("v"), pose.q) if self.config.send_velocity else None
        t_us = self._sample_time_us(pose.stamp_ns)
        odo = px4msgs.make(
            "VehicleOdometry",
            timestamp=t_us,
            timestamp_sample=t_us,
            pose_frame=1 if self.config.north_aligned else 2,
            position=pose.p,
            q=pose.q,
            velocity_frame=3 if v_body is not None else 0,
            velocity=v_body if v_body is not None else [NAN] * 3,
            angular_velocity=[NAN] * 3,
            position_variance=var[:3],
            orientation_variance=var[3:],
            velocity_variance=[NAN] * 3,
            reset_counter=int(msg.get("reset_counter", 0)) & 0xFF,
            quality=int(msg["quality"]),
        )
        out = self._put("vehicle_visual_odometry", odo)
        self._sent[t_us] = self.clock.now_ns()
        while len(self._sent) > 64:
            self._sent.popitem(last=False)
        self._pose_sent(pose)
        return [out]

    # -- setpoints -> offboard_control_mode + trajectory_setpoint, commands -------------------

    def on_setpoint(self, msg: dict[str, Any]) -> list[tuple[str, bytes]]:
        """Store the newest Setpoint; returns its puts right away (if linked and streaming)."""
        if not self._accept_setpoint(msg):
            return []
        now = self.clock.monotonic()
        out = self._commands(self._offboard_commands(now))
        if self.linked and self._streaming():
            out.extend(self._setpoint_puts())
            self._offboard.streamed_one()
            self._next_setpoint = now + 1.0 / self.config.setpoint_hz
        return out

    def _setpoint_puts(self) -> list[tuple[str, bytes]]:
        sp = self._setpoint
        assert sp is not None
        cfg = self.config
        t = self._px4_now_us()
        ocm = px4msgs.make(
            "OffboardControlMode",
            timestamp=t,
            position=True,
            velocity=cfg.use_velocity,
            acceleration=cfg.use_acceleration,
        )
        traj = px4msgs.make(
            "TrajectorySetpoint",
            timestamp=t,
            position=sp["p"],
            velocity=sp["v"] if cfg.use_velocity else [NAN] * 3,
            acceleration=sp["a"] if cfg.use_acceleration else [NAN] * 3,
            jerk=[NAN] * 3,
            yaw=float(sp["yaw"]),
            yawspeed=float(sp["yaw_rate"]) if cfg.use_yaw_rate else NAN,
        )
        self.stats.tick("setpoint_out")
        return [self._put("offboard_control_mode", ocm), self._put("trajectory_setpoint", traj)]

    def _commands(self, cmds: list[Command]) -> list[tuple[str, bytes]]:
        """The handshake's commands as vehicle_command puts (ids and results are MAVLink's)."""
        out = []
        for c in cmds:
            assert self.autopilot is not None
            p = [*c.params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
            vc = px4msgs.make(
                "VehicleCommand",
                timestamp=self._px4_now_us(),
                param1=p[0],
                param2=p[1],
                param3=p[2],
                param4=p[3],
                param5=p[4],
                param6=p[5],
                param7=p[6],
                command=c.command,
                target_system=self.autopilot[0],
                target_component=self.autopilot[1],
                source_system=self.autopilot[0],
                source_component=self.config.source_component,
                confirmation=c.confirmation,
                from_external=True,
            )
            self.stats.count(f"command_sent.{c.command}")
            out.append(self._put("vehicle_command", vc))
        return out

    def _autopilot_view(self) -> AutopilotView:
        st = self._status
        offboard = st is not None and int(st.nav_state) == NAV_STATE_OFFBOARD
        armed = st is not None and int(st.arming_state) == ARMING_STATE_ARMED
        return AutopilotView(armed=armed, px4_main_mode=PX4_MAIN_MODE_OFFBOARD if offboard else 0)

    # -- /fmu/out -> tagvio ----------------------------------------------------------------

    def receive(self, topic: str, payload: bytes) -> list[dict[str, Any]]:
        """One sample PX4 published on /fmu/out/<topic>; returns tagvio messages to publish."""
        ty = PX4_PUBLISHES.get(topic)
        if ty is None:
            self.stats.count("zenoh_unknown")
            return []
        try:
            m = px4msgs.decode(payload, ty)
        except ValueError as err:
            self.stats.count("zenoh_bad")
            self._once("zenoh.bad", "px4bridge: undecodable %s from PX4: %s", topic, err)
            return []
        self.stats.count("zenoh_rx")
        now = self.clock.monotonic()
        self._last_rx = now
        if topic == "vehicle_status":
            self._on_status(m, now)
        if self.autopilot is None:
            self.stats.count("zenoh_unbound")
            return []
        if topic == "vehicle_odometry":
            return self._on_odometry(m)
        handler = {
            "onboard_computer_status": self._on_probe_echo,
            "vehicle_visual_odometry": self._on_vo_echo,
            "estimator_status_flags": self._on_flags,
            "vehicle_command_ack": self._on_ack,
        }.get(topic)
        if handler is not None:
            handler(m)
        return []

    def _on_status(self, m: Any, now: float) -> None:
        self._status = m
        if self.autopilot is None:
            self.autopilot = (int(m.system_id) or 1, int(m.component_id) or 1)
            log.info("px4bridge: PX4 %d/%d on Zenoh", *self.autopilot)
        if not self.link_up:
            self.link_up = True
            self.stats.count("link_up")
            self._link_came_up()

    def _on_probe_echo(self, m: Any) -> None:
        ts1 = self._probes.pop(int(m.uptime), None)
        if ts1 is None:
            self.stats.count("timesync_not_ours")
            return
        self._timesync_sample(ts1, int(m.timestamp) * 1000, self.clock.now_ns())
        self._answered_on_link += 1  # PX4 has no timesync of its own here: an echo is its "answer"

    def _on_vo_echo(self, m: Any) -> None:
        self.stats.count("vo_echoed")
        sent = self._sent.pop(int(m.timestamp_sample), None)
        self.stats.observe_ms("e2e_px4", (int(m.timestamp) - int(m.timestamp_sample)) / 1e3)
        mapped = self.to_autopilot_ns(sent) if sent is not None else None
        if mapped is not None:
            self.stats.observe_ms("px4_delivery", (int(m.timestamp) * 1000 - mapped) / 1e6)
        # the two bytes PX4 v1.17.0 reads past a cut payload, as raw bytes (counters are >= 0)
        self._gauge("px4_vo_quality", int(m.quality) & 0xFF)
        self._gauge("px4_vo_reset_counter", int(m.reset_counter) & 0xFF)

    def _on_flags(self, m: Any) -> None:
        for name in ("cs_ev_pos", "cs_ev_hgt", "cs_ev_yaw"):
            self._gauge(f"px4_{name}", int(bool(getattr(m, name))))
        for name in ("reject_hor_pos", "reject_ver_pos", "reject_yaw"):
            if getattr(m, name):
                self.stats.count(f"px4_{name}")

    def _on_ack(self, m: Any) -> None:
        if int(m.target_component) not in (0, self.config.source_component):
            return
        if not self._offboard.on_ack(int(m.command), int(m.result), self.clock.monotonic()):
            self.stats.count("command_ack_unexpected")

    def _on_odometry(self, m: Any) -> list[dict[str, Any]]:
        p = [float(x) for x in m.position]
        q = [float(x) for x in m.q]
        if not all(math.isfinite(x) for x in p + q) or abs(math.sqrt(sum(x * x for x in q)) - 1) > 0.05:
            self.stats.count("ekf_invalid")
            return []
        if not self.config.publish_ekf:
            return []
        v = [float(x) for x in m.velocity]
        if _VELOCITY_FRAME_MAP.get(int(m.velocity_frame)) == "body":
            v = map_velocity(v, q)
        v = [x if math.isfinite(x) else NAN for x in v]
        var = [float(x) for x in (*m.position_variance, *m.orientation_variance)]
        var = [x if math.isfinite(x) else NAN for x in var]
        t_us = int(m.timestamp_sample)
        local = self.timesync.to_local(t_us * 1000) if self.timesync.converged else None
        stamp = local if local is not None and local > 0 else self.clock.now_ns()
        self._odom_seq += 1
        msg = header("tagvio.Odometry/1", stamp_ns=stamp, seq=self._odom_seq, source=self.source)
        msg.update(
            frame="ned" if self.config.north_aligned else "local_frd",
            p=p,
            q=q,
            time_usec=t_us,
            v=v,
            pose_var=var,
        )
        self.stats.tick("ekf_out")
        return [msg]

    # -- periodic ------------------------------------------------------------------------------

    def tick(self) -> list[tuple[str, bytes]]:
        """Periodic work; returns the puts to make now (call it at >= 50 Hz)."""
        now = self.clock.monotonic()
        self._check_wall_clock()
        if self.link_up and now - self._last_rx > self.config.link_timeout_s:
            self.stats.count("link_lost")
            log.warning("px4bridge: PX4 silent on Zenoh for %.1f s: link lost", now - self._last_rx)
            self._reset_link_state()
        out: list[tuple[str, bytes]] = []
        if not self.linked:
            return out
        period = self._timesync_period()
        due = self._timesync_due + period
        if now >= due:
            self._timesync_due = due if now - due < period else now
            out.append(self._probe())
        out.extend(self._commands(self._offboard_commands(now)))
        if self._streaming() and now >= self._next_setpoint:
            self._next_setpoint = now + 1.0 / self.config.setpoint_hz
            out.extend(self._setpoint_puts())
            self._offboard.streamed_one()
        return out

    def _probe(self) -> tuple[str, bytes]:
        self._probe_seq = (self._probe_seq + 1) & 0xFFFFFFFF
        self._probes[self._probe_seq] = self.clock.now_ns()
        while len(self._probes) > 64:
            self._probes.popitem(last=False)
        return self._put(
            "onboard_computer_status", px4msgs.make("OnboardComputerStatus", uptime=self._probe_seq)
        )

    # -- status ----------------------------------------------------------------------------------

    def health_state(self) -> tuple[str, str]:
        """(state, message) for Health: ok only with PX4 heard and the clock mapping trusted."""
        s = self.status()
        if self.autopilot is None:
            return "starting", "no PX4 vehicle_status on Zenoh yet"
        if not self.link_up:
            return "degraded", "PX4 silent on Zenoh (link lost)"
        ts = (
            f"clock map offset {s['timesync_offset_ms']:.3f} ms rtt {s['timesync_rtt_ms']:.3f} ms"
            if s["timesync_converged"]
            else f"clock map not converged ({s['timesync_samples']} echoes): poses held"
        )
        msg = f"PX4 {s['autopilot'][0]}/{s['autopilot'][1]} on Zenoh; {ts}; offboard {s['offboard']}"
        return ("ok" if s["timesync_converged"] else "degraded"), msg
