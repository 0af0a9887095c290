"""A minimal PX4-like MAVLink peer for the px4bridge tests (in memory or over UDP).

Honest about the parts the bridge depends on, modelled on PX4's mavlink module:
- HEARTBEAT as MAV_AUTOPILOT_PX4 (sysid 1, compid 1) at 1 Hz, custom_mode with the PX4 main
  mode in bits 16..23 and MAV_MODE_FLAG_SAFETY_ARMED when armed;
- TIMESYNC like ``mavlink_timesync.cpp``: a request (tc1 = 0) is answered with
  tc1 = own clock (ns), ts1 echoed; it also sends its own requests at 10 Hz;
- its clock is the "autopilot clock": the test's clock plus an injected offset (and skew);
- ODOMETRY in: recorded with the arrival time in its own clock;
- SET_POSITION_TARGET_LOCAL_NED in: recorded; DO_SET_MODE OFFBOARD is accepted only while
  setpoints arrive (< 0.5 s old, PX4's offboard timeout), arming only in OFFBOARD, NAV_LAND
  switches to AUTO.LAND (main 4, sub 6); every COMMAND_LONG gets a COMMAND_ACK;
- streams ODOMETRY (LOCAL_NED / BODY_FRD, velocity in body axes, as PX4 does),
  ATTITUDE_QUATERNION and LOCAL_POSITION_NED of a fixed or settable state.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from tagvio.clock import Clock

OFFBOARD_MAIN = 6
AUTO_MAIN, LAND_SUB = 4, 6


@dataclass
class Received:
    """One message as the peer saw it: decoded, arrival time in the autopilot clock (ns)."""

    msg: Any
    t_autopilot_ns: int


@dataclass
class FakePX4:
    """The PX4-like endpoint. ``receive(bytes)`` in, ``tick()`` / ``outbox`` out."""

    clock: Clock
    offset_ns: int = 37_000_000_000
    skew: float = 0.0
    sysid: int = 1
    compid: int = 1
    telemetry_hz: float = 50.0
    p: tuple[float, float, float] = (1.0, 2.0, -1.5)
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    v_body: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heartbeats: bool = True
    received: list[Received] = field(default_factory=list)
    outbox: list[bytes] = field(default_factory=list)
    main_mode: int = 3  # POSCTL
    sub_mode: int = 0
    armed: bool = False
    last_setpoint_ns: int = -(10**18)
    acks: list[tuple[int, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx.robust_parsing = True
        self._t0 = self.clock.now_ns()
        self._next_hb = self._next_ts = self._next_tel = -math.inf
        self.ts_answers: list[tuple[int, int, int]] = []
        self.hb_sent: list[float] = []

    # the autopilot's clock --------------------------------------------------------------
    def now_ns(self) -> int:
        """Autopilot clock: local + offset + skew * elapsed."""
        local = self.clock.now_ns()
        return local + self.offset_ns + round(self.skew * (local - self._t0))

    def autopilot_time_of(self, local_ns: int) -> int:
        """What the autopilot clock read at local time ``local_ns`` (ground truth for tests)."""
        return local_ns + self.offset_ns + round(self.skew * (local_ns - self._t0))

    # in -----------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        """Parse one datagram from the bridge."""
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            now = self.now_ns()
            self.received.append(Received(m, now))
            t = m.get_type()
            if t == "TIMESYNC":
                if m.tc1 == 0:
                    self._send(self.mav.timesync_encode(now, m.ts1))
                else:
                    self.ts_answers.append((m.ts1, m.tc1, now))
            elif t == "SET_POSITION_TARGET_LOCAL_NED":
                self.last_setpoint_ns = now
            elif t == "COMMAND_LONG":
                self._command(m, now)

    def _command(self, m: Any, now: int) -> None:
        result = mavlink.MAV_RESULT_ACCEPTED
        if m.command == mavlink.MAV_CMD_DO_SET_MODE:
            if int(m.param2) == OFFBOARD_MAIN and now - self.last_setpoint_ns > 500_000_000:
                result = mavlink.MAV_RESULT_DENIED
            else:
                self.main_mode, self.sub_mode = int(m.param2), int(m.param3)
        elif m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1.0 and self.main_mode != OFFBOARD_MAIN:
                result = mavlink.MAV_RESULT_DENIED
            else:
                self.armed = m.param1 == 1.0
        elif m.command == mavlink.MAV_CMD_NAV_LAND:
            self.main_mode, self.sub_mode = AUTO_MAIN, LAND_SUB
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.acks.append((int(m.command), result))
        self._send(
            self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        )

    def of_type(self, name: str) -> list[Received]:
        """Everything received of one MAVLink type."""
        return [r for r in self.received if r.msg.get_type() == name]

    # out ----------------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        self.outbox.append(bytes(msg.pack(self.mav)))

    def take(self) -> list[bytes]:
        """Packets to deliver to the bridge."""
        out, self.outbox = self.outbox, []
        return out

    def tick(self) -> list[bytes]:
        """Heartbeat 1 Hz, TIMESYNC requests 10 Hz, telemetry at telemetry_hz."""
        t = self.clock.monotonic()
        now = self.now_ns()
        if self.heartbeats and t >= self._next_hb:
            self._next_hb = t + 1.0
            self.hb_sent.append(t)
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
            )
            custom = (self.main_mode << 16) | (self.sub_mode << 24)
            self._send(
                self.mav.heartbeat_encode(
                    mavlink.MAV_TYPE_QUADROTOR,
                    mavlink.MAV_AUTOPILOT_PX4,
                    base,
                    custom,
                    mavlink.MAV_STATE_ACTIVE,
                )
            )
        if t >= self._next_ts:
            self._next_ts = t + 0.1
            self._send(self.mav.timesync_encode(0, now))
        if self.telemetry_hz > 0 and t >= self._next_tel:
            self._next_tel = t + 1.0 / self.telemetry_hz
            us = now // 1000
            cov = [0.01] * 21
            self._send(
                self.mav.odometry_encode(
                    us,
                    mavlink.MAV_FRAME_LOCAL_NED,
                    mavlink.MAV_FRAME_BODY_FRD,
                    *self.p,
                    list(self.q),
                    *self.v_body,
                    0.0,
                    0.0,
                    0.0,
                    cov,
                    cov,
                    0,
                    mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
                    100,
                )
            )
            ms = (now // 1_000_000) & 0xFFFFFFFF
            self._send(self.mav.attitude_quaternion_encode(ms, *self.q, 0.0, 0.0, 0.0))
            self._send(self.mav.local_position_ned_encode(ms, *self.p, 0.0, 0.0, 0.0))
        return self.take()


@dataclass
class Link:
    """A one-way link with a delay of base + U(0, jitter) seconds per packet (seeded, in order
    of arrival, so packets may overtake each other as on a real radio)."""

    clock: Clock
    base_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0
    drop: float = 0.0
    _q: list[tuple[int, int, bytes]] = field(default_factory=list)
    _n: int = 0

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def send(self, packets: list[bytes]) -> None:
        """Put packets on the link now."""
        now = self.clock.now_ns()
        for p in packets:
            if self.drop and self.rng.random() < self.drop:
                continue
            delay = self.base_s + self.rng.uniform(0.0, self.jitter_s)
            self._n += 1
            self._q.append((now + round(delay * 1e9), self._n, p))

    def next_due(self) -> int:
        """Delivery time of the next packet (ns), or a huge number when empty."""
        return min((x[0] for x in self._q), default=2**62)

    def due(self) -> list[bytes]:
        """Packets whose delivery time has come, in delivery order."""
        now = self.clock.now_ns()
        ready = sorted(x for x in self._q if x[0] <= now)
        self._q = [x for x in self._q if x[0] > now]
        return [p for _, _, p in ready]


@dataclass
class Lockstep:
    """Bridge core <-> FakePX4 over two Links on one SimClock, stepped by ``run``."""

    clock: Any
    core: Any
    peer: FakePX4
    up: Link  # bridge -> autopilot
    down: Link  # autopilot -> bridge
    published: list[dict[str, Any]] = field(default_factory=list)

    def step(self, dt_s: float) -> None:
        """Advance the clock by dt_s; every packet is delivered at its exact due time, and a
        receiver's immediate replies (TIMESYNC answers) leave at that same instant."""
        target = self.clock.now_ns() + round(dt_s * 1e9)
        while True:
            nxt = min(self.up.next_due(), self.down.next_due())
            if nxt > target:
                break
            self.clock.set_ns(max(nxt, self.clock.now_ns()))
            for pkt in self.down.due():
                self.published.extend(self.core.receive(pkt))
                self.up.send(self.core.take_outgoing())
            for pkt in self.up.due():
                self.peer.receive(pkt)
                self.down.send(self.peer.take())
        self.clock.set_ns(target)
        self.up.send(self.core.tick())
        self.down.send(self.peer.tick())

    def run(self, seconds: float, dt_s: float = 0.002, every: Any = None) -> None:
        """Step for ``seconds``; ``every(self)`` is called after each step."""
        for _ in range(round(seconds / dt_s)):
            self.step(dt_s)
            if every is not None:
                every(self)

    def send_to_autopilot(self, packets: list[bytes]) -> None:
        """Packets from a Zenoh-side call (on_vision_pose / on_setpoint)."""
        self.up.send(packets)


def make_lockstep(
    config: Any = None,
    *,
    offset_s: float = 37.0,
    skew: float = 0.0,
    base_s: float = 0.002,
    jitter_s: float = 0.0,
    seed: int = 1,
    **peer_kw: Any,
) -> Lockstep:
    """A bridge core and a FakePX4 joined by jittery links on a SimClock."""
    from services.px4bridge.config import Config
    from services.px4bridge.core import BridgeCore
    from tagvio.clock import SimClock

    clock = SimClock()
    core = BridgeCore(config or Config(), clock)
    peer = FakePX4(clock, offset_ns=round(offset_s * 1e9), skew=skew, **peer_kw)
    up = Link(clock, base_s, jitter_s, seed=seed)
    down = Link(clock, base_s, jitter_s, seed=seed + 1000)
    return Lockstep(clock, core, peer, up, down)


class UdpPX4:
    """FakePX4 on a real UDP socket in a thread (wall clock): binds ``port``, sends to ``to``.

    Use as a context manager; ``peer`` (the FakePX4) is read under ``lock``.
    """

    def __init__(self, port: int, to: tuple[str, int], **peer_kw: Any) -> None:
        import socket
        import threading

        from tagvio.clock import WallClock

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.005)
        self.to = to
        self.lock = threading.Lock()
        self.peer = FakePX4(WallClock(), **peer_kw)
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-px4", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            except OSError as err:  # e.g. ICMP port unreachable before the bridge binds
                self.errors.append(repr(err))
                data = b""
            with self.lock:
                if data:
                    self.peer.receive(data)
                out = self.peer.tick()
            for pkt in out:
                try:
                    self.sock.sendto(pkt, self.to)
                except OSError as err:
                    self.errors.append(repr(err))

    def send_raw(self, data: bytes) -> None:
        """Put arbitrary bytes on the wire (garbage tests)."""
        self.sock.sendto(data, self.to)

    def __enter__(self) -> UdpPX4:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


class SimLockstep:
    """BridgeCore <-> the real simulator's MavlinkEndpoint (services/sim), in memory, one SimClock.

    Packets travel over two seeded Links and are delivered at their exact due time with the
    autopilot's exact clock (``now_us``), so timestamps are not quantised by the step; the
    vehicle itself is stepped every ``dt`` (4 ms = the sim's IMU/EKF/control period).
    """

    def __init__(
        self,
        bridge_config: Any = None,
        sim_config: Any = None,
        *,
        base_s: float = 0.001,
        jitter_s: float = 0.0,
        seed: int = 1,
    ) -> None:
        from services.px4bridge.config import Config
        from services.px4bridge.core import BridgeCore
        from services.sim.autopilot import Autopilot
        from services.sim.config import Config as SimConfig
        from services.sim.mavlink_endpoint import MavlinkEndpoint
        from tagvio.clock import SimClock

        self.clock = SimClock()
        self.ap = Autopilot(sim_config or SimConfig(), clock=self.clock)
        self.ep = MavlinkEndpoint(self.ap)
        self.core = BridgeCore(bridge_config or Config(), self.clock)
        self.up = Link(self.clock, base_s, jitter_s, seed=seed)
        self.down = Link(self.clock, base_s, jitter_s, seed=seed + 1000)
        self.published: list[dict[str, Any]] = []
        self.sent: list[bytes] = []  # everything the bridge put on the wire

    def ap_us(self) -> int:
        """The autopilot clock now (us since its boot), exact between steps."""
        return (self.clock.now_ns() - self.ap.boot_unix_ns) // 1000

    def ap_us_of(self, unix_ns: int) -> float:
        """The autopilot clock at a local (UNIX) instant, us (ground truth for stamps)."""
        return (unix_ns - self.ap.boot_unix_ns) / 1000

    def to_autopilot(self, packets: list[bytes]) -> None:
        """Bridge output onto the up link (recorded)."""
        self.sent.extend(packets)
        self.up.send(packets)

    def step(self, dt_s: float = 0.004) -> None:
        """Advance by dt_s: exact-time deliveries, then the vehicle step and both ticks."""
        target = self.clock.now_ns() + round(dt_s * 1e9)
        while True:
            nxt = min(self.up.next_due(), self.down.next_due())
            if nxt > target:
                break
            self.clock.set_ns(max(nxt, self.clock.now_ns()))
            for pkt in self.down.due():
                self.published.extend(self.core.receive(pkt))
                self.to_autopilot(self.core.take_outgoing())
            for pkt in self.up.due():
                self.ep.receive(pkt, now_us=self.ap_us())
                self.down.send(self.ep.poll_outgoing(now_us=self.ap_us()))
        self.clock.set_ns(target)
        self.ap.step(dt_s)
        self.to_autopilot(self.core.tick())
        self.down.send(self.ep.poll_outgoing())

    def run(self, seconds: float, dt_s: float = 0.004, every: Any = None) -> None:
        """Step for ``seconds``; ``every(self)`` after each step."""
        for _ in range(round(seconds / dt_s)):
            self.step(dt_s)
            if every is not None:
                every(self)

    def truth_pose(self, seq: int, stamp_ns: int) -> dict[str, Any]:
        """A VisionPose of the simulated vehicle's true pose now (1 cm, ~0.6 deg sigma), stamped ``stamp_ns``."""
        from tagvio import wire

        tr = self.ap.truth()
        msg = wire.header("tagvio.VisionPose/1", stamp_ns=stamp_ns, seq=seq, source="truth")
        msg.update(
            estimator="truth",
            valid=True,
            p=[float(x) for x in tr["p"]],
            q=[float(x) for x in tr["q"]],
            cov=[1e-4 if i % 7 == 0 else 0.0 for i in range(36)],
            quality=90,
            n_used=5,
            n_tags=5,
            reset_counter=0,
            compute_ms=1.0,
            candidates=[],
        )
        return msg


class Tap:
    """A tiny MAVLink router (like mavlink-router on a companion computer), in a thread.

    Forwards datagrams between an autopilot (it sends to ``autopilot_side`` port) and the
    bridge (``udpin`` on ``bridge``), and mirrors every datagram of both directions to
    ``mirror`` (MAVSDK) from one socket, so a third program sees the whole link.
    """

    def __init__(
        self,
        autopilot_side: int,
        autopilot: tuple[str, int],
        bridge: tuple[str, int],
        mirror: tuple[str, int],
    ) -> None:
        import socket
        import threading

        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", autopilot_side))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.c.bind(("127.0.0.1", 0))
        self.autopilot, self.bridge, self.mirror = autopilot, bridge, mirror
        self.counts = {"to_bridge": 0, "to_autopilot": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-tap", daemon=True)

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.a, self.b], [], [], 0.05)
            for s in ready:
                data, _ = s.recvfrom(65535)
                if s is self.a:
                    self.b.sendto(data, self.bridge)
                    self.counts["to_bridge"] += 1
                else:
                    self.a.sendto(data, self.autopilot)
                    self.counts["to_autopilot"] += 1
                self.c.sendto(data, self.mirror)

    def __enter__(self) -> Tap:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for s in (self.a, self.b, self.c):
            s.close()
