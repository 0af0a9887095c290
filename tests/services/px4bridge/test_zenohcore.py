"""ZenohCore in lockstep against a stand-in for PX4's Zenoh module (the real one: tests/px4).

The stand-in does what src/modules/zenoh does: it decodes each put with PX4 v1.17.0's payload
guard (a payload longer than sizeof(uORB struct) + 4 is dropped), overwrites ``timestamp`` with
its own clock (local + 37 s offset, one-way delays 1-6 ms), and publishes its echo topics back;
its commander acks vehicle_command and switches mode/arming like PX4's.
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
import pytest
from test_px4bridge_core import BAD_POSES, setpoint, vision_pose

from services.px4bridge.config import Config
from services.px4bridge.zenohcore import PX4_PUBLISHES, ZenohCore
from tagvio import px4msgs, wire
from tagvio.clock import SimClock

OFFSET_NS = 37_000_000_123


class FakePx4Zenoh:
    """PX4's Zenoh module + commander, as far as the bridge can tell (module docstring)."""

    def __init__(self, clock: SimClock, seed: int = 1) -> None:
        self.clock = clock
        self.rng = random.Random(seed)
        self.inbox: list[tuple[int, str, bytes]] = []  # (deliver at local ns, key, payload)
        self.outbox: list[tuple[int, str, bytes]] = []
        self.received: dict[str, list[Any]] = {}
        self.dropped_by_guard = 0
        self.captures: list[int] = []  # capture stamps of the poses offered to the bridge (local ns)
        self.armed, self.nav_state = False, 4
        self.keys_in = {px4msgs.topic_key(f"/fmu/in/{t}", ty): (t, ty) for t, ty in _SUBS.items()}
        self.keys_out = {t: px4msgs.topic_key(f"/fmu/out/{t}", ty) for t, ty in PX4_PUBLISHES.items()}

    def px4_us(self) -> int:
        return (self.clock.now_ns() + OFFSET_NS) // 1000

    def delay(self) -> int:
        return int(self.rng.uniform(1e6, 6e6))

    def put(self, key: str, payload: bytes) -> None:
        self.inbox.append((self.clock.now_ns() + self.delay(), key, payload))

    def publish(self, topic: str, type_name: str, msg: Any) -> None:
        enc = px4msgs.encode(msg).payload + bytes(24)  # PX4 sends its whole buffer
        self.outbox.append((self.clock.now_ns() + self.delay(), topic, enc))

    def step(self) -> None:
        now = self.clock.now_ns()
        due = [x for x in self.inbox if x[0] <= now]
        self.inbox = [x for x in self.inbox if x[0] > now]
        for _, key, payload in due:
            topic, ty = self.keys_in[key]
            limit = px4msgs.v117_limit(ty)
            if limit is not None and len(payload) > limit:
                self.dropped_by_guard += 1
                continue
            # what PX4 v1.17.0 reads past a cut payload: other bytes of its buffer (measured: 0, 151, -63 ...)
            padded = payload + b"\xc1" * (px4msgs.cdr_size(ty) - len(payload))
            m = px4msgs.decode(padded, ty)
            m.timestamp = self.px4_us()  # fix_timestamp
            self.received.setdefault(topic, []).append(m)
            if topic in ("onboard_computer_status", "vehicle_visual_odometry"):
                self.publish(topic, ty, m)
            if topic == "vehicle_command":
                self._command(m)

    def _command(self, m: Any) -> None:
        if m.command == 176 and int(m.param2) == 6:
            self.nav_state = 14
        if m.command == 400:
            self.armed = m.param1 == 1.0
        ack = px4msgs.make(
            "VehicleCommandAck",
            timestamp=self.px4_us(),
            command=m.command,
            result=0,
            target_system=m.source_system,
            target_component=m.source_component,
        )
        self.publish("vehicle_command_ack", "VehicleCommandAck", ack)

    def status(self) -> None:
        st = px4msgs.make(
            "VehicleStatus",
            timestamp=self.px4_us(),
            arming_state=2 if self.armed else 1,
            nav_state=self.nav_state,
            system_id=1,
            component_id=1,
        )
        self.publish("vehicle_status", "VehicleStatus", st)

    def take(self) -> list[tuple[str, bytes]]:
        now = self.clock.now_ns()
        due = [(t, p) for at, t, p in self.outbox if at <= now]
        self.outbox = [x for x in self.outbox if x[0] > now]
        return due


_SUBS = {
    "vehicle_visual_odometry": "VehicleOdometry",
    "offboard_control_mode": "OffboardControlMode",
    "trajectory_setpoint": "TrajectorySetpoint",
    "vehicle_command": "VehicleCommand",
    "onboard_computer_status": "OnboardComputerStatus",
}


def run(core: ZenohCore, px4: FakePx4Zenoh, seconds: float, vision_hz: float = 0.0, sp: bool = False) -> None:
    """Step both every 5 ms; VisionPose (captured 2 ms before) and Setpoint at their rates."""
    clock = px4.clock
    steps = round(seconds / 0.005)
    for i in range(steps):
        clock.advance(0.005)
        if i % 100 == 0:
            px4.status()
        px4.step()
        for topic, payload in px4.take():
            core.receive(topic, payload)
        out = core.tick()
        if vision_hz and i % round(1 / vision_hz / 0.005) == 0:
            px4.captures.append(clock.now_ns() - 2_000_000)
            out += core.on_vision_pose(vision_pose(px4.captures[-1], seq=i + 1))
        if sp and i % 10 == 0:
            out += core.on_setpoint(setpoint(clock.now_ns(), seq=i + 1, arm=True))
        for key, payload in out:
            px4.put(key, payload)


def pair(**cfg: Any) -> tuple[ZenohCore, FakePx4Zenoh]:
    clock = SimClock()
    return ZenohCore(Config(transport="zenoh", **cfg), clock), FakePx4Zenoh(clock)


def test_poses_held_until_the_clock_map_converges_then_stamped_in_px4_time() -> None:
    """The echo round trips converge the map; poses before are dropped (unsynced), none sent UNIX-stamped;
    after, timestamp_sample = capture in PX4's clock within the delay asymmetry (< 3 ms)."""
    core, px4 = pair()
    run(core, px4, 3.0, vision_hz=20)
    assert core.timesync.converged
    assert core.stats.counter("vo_dropped.unsynced") >= 1
    got = px4.received["vehicle_visual_odometry"]
    assert len(got) >= 40
    assert core.stats.counter("vo_sent_unsynced") == 0
    captures = np.array(px4.captures, dtype=np.int64)
    err_ms = []
    for m in got:
        local = m.timestamp_sample * 1000 - OFFSET_NS  # the stamp taken back out of PX4's clock
        err_ms.append((local - captures[np.argmin(np.abs(captures - local))]) / 1e6)
    assert np.max(np.abs(err_ms)) < 3.0  # half the delay asymmetry (1..6 ms legs) plus 1 us rounding
    age_ms = np.array([(m.timestamp - m.timestamp_sample) / 1e3 for m in got])
    assert np.all(age_ms > 0)  # never "arrived before it was captured"


def test_v117_guard_cut_payloads_reach_px4_full_ones_do_not() -> None:
    """Guard v1.17.0: every pose reaches PX4 (cut to 116 bytes); guard none: PX4 v1.17.0 drops them all."""
    core, px4 = pair()
    run(core, px4, 2.0, vision_hz=20)
    assert px4.dropped_by_guard == 0 and len(px4.received["vehicle_visual_odometry"]) > 10
    assert core.stats.counter("px4_payload_cut.vehicle_visual_odometry") == core.stats.counter("vo_forwarded")
    m = px4.received["vehicle_visual_odometry"][-1]
    assert m.quality == -63 and m.reset_counter == 0xC1  # not ours (80, 0): read past the payload
    wire.validate(core.stats.snapshot())  # Health stays valid with PX4's garbage in its gauges
    assert list(m.position) == pytest.approx([1.0, 2.0, -1.0])
    assert list(m.position_variance) == pytest.approx([1e-4, 2e-4, 3e-4])
    core2, px4b = pair(zenoh_payload_guard="none")
    run(core2, px4b, 2.0, vision_hz=20)
    assert "vehicle_visual_odometry" not in px4b.received
    assert px4b.dropped_by_guard == core2.stats.counter("vo_forwarded") > 10


@pytest.mark.parametrize(("name", "change", "reason"), BAD_POSES, ids=[b[0] for b in BAD_POSES])
def test_bad_vision_pose_dropped_with_the_mavlink_cores_reason(
    name: str, change: dict[str, Any], reason: str
) -> None:
    """The shared rules: the same bad poses as test_px4bridge_core, the same counters, nothing sent."""
    core, px4 = pair()
    run(core, px4, 2.0)
    assert core.on_vision_pose(vision_pose(px4.clock.now_ns(), **change)) == []
    assert core.stats.counter(f"vo_dropped.{reason}") == 1
    assert len(core.on_vision_pose(vision_pose(px4.clock.now_ns(), seq=2))) == 1


def test_offboard_over_zenoh_streams_then_switches_mode_and_arms() -> None:
    """offboard true + arm: offboard_control_mode and trajectory_setpoint stream at setpoint_hz,
    then vehicle_command DO_SET_MODE(offboard) and ARM, both acked: the handshake is active."""
    core, px4 = pair(offboard=True, offboard_require_vision_s=0.5)
    run(core, px4, 4.0, vision_hz=20, sp=True)
    assert core.offboard_state == "active"
    assert px4.armed and px4.nav_state == 14
    cmds = [m.command for m in px4.received["vehicle_command"]]
    assert cmds[:2] == [176, 400]
    ocm = px4.received["offboard_control_mode"][-1]
    assert ocm.position and ocm.velocity and ocm.acceleration
    tr = px4.received["trajectory_setpoint"][-1]
    assert list(tr.position) == pytest.approx([0.5, 1.0, -1.0]) and tr.yaw == pytest.approx(0.5)
    assert all(math.isnan(x) for x in tr.jerk)
    n = len(px4.received["trajectory_setpoint"])
    assert 60 <= n <= 160  # 20 Hz stream + each Setpoint at once (as the MAVLink core), ~3.9 s
    assert core.stats.counter("command_ack.176.0") == 1 and core.stats.counter("command_ack.400.0") == 1


def test_px4_odometry_to_ekf_odometry_and_link_loss() -> None:
    """/fmu/out/vehicle_odometry -> tagvio.Odometry/1 (stamp mapped back to UNIX); PX4 silent -> link lost."""
    core, px4 = pair()
    run(core, px4, 2.0)
    q = [math.cos(0.3), 0.0, 0.0, math.sin(0.3)]
    t_us = px4.px4_us() - 10_000
    odo = px4msgs.make(
        "VehicleOdometry",
        timestamp=t_us,
        timestamp_sample=t_us,
        pose_frame=1,
        position=[1, 2, -3],
        q=q,
        velocity_frame=3,
        velocity=[1, 0, 0],
        position_variance=[0.01, 0.02, 0.03],
    )
    out = core.receive("vehicle_odometry", px4msgs.encode(odo).payload + bytes(24))
    assert len(out) == 1 and out[0]["schema"] == "tagvio.Odometry/1"
    assert out[0]["p"] == pytest.approx([1, 2, -3]) and out[0]["time_usec"] == t_us
    assert out[0]["v"] == pytest.approx([math.cos(0.6), math.sin(0.6), 0.0], abs=1e-6)  # body -> map
    assert abs(out[0]["stamp_ns"] - (t_us * 1000 - OFFSET_NS)) < 4e6
    assert core.receive("vehicle_odometry", b"\x00\x01\x00\x00garbage") == []
    assert core.stats.counter("zenoh_bad") == 1
    for _ in range(700):  # 3.5 s without PX4
        px4.clock.advance(0.005)
        core.tick()
    assert core.stats.counter("link_lost") == 1 and not core.linked
    assert core.on_vision_pose(vision_pose(px4.clock.now_ns())) == []
    assert core.stats.counter("vo_dropped.no_autopilot") == 1
