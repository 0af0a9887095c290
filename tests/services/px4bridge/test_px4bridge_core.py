"""px4bridge core in lockstep against a PX4-like peer (tests/services/px4bridge/px4bridge_peer.py).

Everything runs in one process on a SimClock with simulated links (deterministic seeds):
MAVLink bytes go through pymavlink on both ends, the bridge core owns no socket.
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
import pytest
from px4bridge_peer import FakePX4, make_lockstep
from pymavlink.dialects.v20 import common as mavlink

from services.px4bridge.config import Config
from services.px4bridge.convert import (
    UPPER_TRIANGLE,
    euler_zyx,
    pose_covariance_urt,
    urt_to_matrix,
)
from services.px4bridge.core import BridgeCore
from tagvio import wire
from tagvio.clock import SimClock
from tagvio.geometry import quat_to_rot, rot_to_quat
from tagvio.wire import header


def vision_pose(stamp_ns: int, seq: int = 1, **kw: Any) -> dict[str, Any]:
    msg = header("tagvio.VisionPose/1", stamp_ns=stamp_ns, seq=seq, source="estimator")
    msg.update(
        estimator="test",
        valid=True,
        p=[1.0, 2.0, -1.0],
        q=[1.0, 0.0, 0.0, 0.0],
        cov=list(np.diag([1e-4, 2e-4, 3e-4, 4e-4, 5e-4, 6e-4]).ravel()),
        quality=80,
        n_used=3,
        n_tags=3,
        reset_counter=0,
        compute_ms=1.0,
        candidates=[],
    )
    msg.update(kw)
    return msg


def setpoint(stamp_ns: int, seq: int = 1, **kw: Any) -> dict[str, Any]:
    msg = header("tagvio.Setpoint/1", stamp_ns=stamp_ns, seq=seq, source="offboard")
    msg.update(p=[0.5, 1.0, -1.0], v=[0.1, 0.2, 0.3], a=[0.01, 0.02, 0.03], yaw=0.5, yaw_rate=0.05)
    msg.update(kw)
    return msg


def linked(config: Config | None = None, **kw: Any):
    """A lockstep pair after 2 s: heartbeats exchanged, timesync converged."""
    ls = make_lockstep(config, telemetry_hz=kw.pop("telemetry_hz", 10.0), **kw)
    ls.run(2.0, dt_s=0.005)
    return ls


def test_timesync_37s_offset_20ms_jitter_within_1ms() -> None:
    """Acceptance: capture time mapped into the autopilot clock within 1 ms.

    1. Autopilot clock = bridge clock + 37 s (+ 20 ppm skew); each link leg delays every
       packet by 2 ms + U(0, 20 ms) (seeded), so packets overtake each other.
    2. Run 12 s (timesync at 10 Hz), then send a VisionPose every 50 ms for 20 s, each
       captured 30 ms before it is sent.
    Result: every ODOMETRY.time_usec that the peer receives equals the autopilot clock at the
    capture instant within 1 ms (the peer knows its true clock); Health says converged.
    """
    worst = []
    for seed in (1, 2, 3):
        ls = make_lockstep(jitter_s=0.020, skew=20e-6, seed=seed, telemetry_hz=5.0)
        ls.run(12.0, dt_s=0.005)
        assert ls.core.status()["timesync_converged"]
        stamps: list[int] = []
        k = [0]

        def every(lk: Any, stamps: list[int] = stamps, k: list[int] = k) -> None:
            k[0] += 1
            if k[0] % 10 == 0:
                stamp = lk.clock.now_ns() - 30_000_000
                stamps.append(stamp)
                lk.send_to_autopilot(lk.core.on_vision_pose(vision_pose(stamp, k[0])))

        n0 = len(ls.peer.of_type("ODOMETRY"))
        ls.run(20.0, dt_s=0.005, every=every)
        ls.run(0.1, dt_s=0.005)
        got = ls.peer.of_type("ODOMETRY")[n0:]
        assert len(got) == len(stamps) == 400
        by_stamp = sorted(r.msg.time_usec for r in got)
        truth = sorted(ls.peer.autopilot_time_of(s) / 1000 for s in stamps)
        err_ms = np.abs(np.array(by_stamp) - np.array(truth)) / 1000
        worst.append(float(err_ms.max()))
        assert err_ms.max() < 1.0, (seed, err_ms.max())
        state, message = ls.core.health_state()
        assert state == "ok" and "timesync offset 370" in message
    print(f"timesync max |time_usec - capture in autopilot clock| per seed: {worst} ms")


def test_unsynced_pose_is_sent_with_unix_stamp_and_counted() -> None:
    """Before convergence poses are held for timesync_wait_s, then go out UNIX-stamped.

    1. Autopilot heartbeat arrives, but it never answers TIMESYNC (peer drops our requests).
    2. A pose right away, and one every 0.1 s.
    Result: for timesync_wait_s (0.5 s) after the link came up poses are dropped
    (vo_dropped.unsynced: a UNIX stamp would be off by the offset PX4 still holds from a previous
    bridge); after that ODOMETRY is sent with time_usec = UNIX capture us (PX4 stamps it by
    arrival), counted in vo_sent_unsynced; TIMESYNC requests went out at the burst rate;
    Health state degraded with 'not converged'.
    """
    clock = SimClock()
    core = BridgeCore(Config(), clock)
    peer = FakePX4(clock)
    for pkt in peer.tick():  # heartbeat + its own TIMESYNC request; our requests are never answered
        core.receive(pkt)
    t_up = clock.monotonic()
    sent: list[tuple[float, int, bytes]] = []
    requests = 0
    for k in range(100):  # 1 s, tick every 10 ms, a pose every 100 ms
        clock.advance(0.01)
        requests += len([p for p in core.tick() if p[7] == mavlink.MAVLINK_MSG_ID_TIMESYNC])
        if k % 10 == 0:
            stamp = clock.now_ns() - 10_000_000
            for pkt in core.on_vision_pose(vision_pose(stamp, seq=k)):
                sent.append((clock.monotonic() - t_up, stamp, pkt))
    held = core.stats.counter("vo_dropped.unsynced")
    assert held == 5  # at 0.01, 0.11, ..., 0.41 s
    assert sent and all(t >= Config().timesync_wait_s for t, _, _ in sent) and len(sent) == 5
    for _, _, pkt in sent:
        peer.receive(pkt)
    assert [r.msg.time_usec for r in peer.of_type("ODOMETRY")] == [st // 1000 for _, st, _ in sent]
    assert core.stats.counter("vo_sent_unsynced") == 5
    assert requests >= 95  # 100 Hz while not converged
    state, message = core.health_state()
    assert state == "degraded" and "not converged" in message


def test_odometry_fields_frames_quaternion_covariance() -> None:
    """ODOMETRY carries the documented frames, q order, covariance layout and counters.

    1. Send a pose with a 30 deg yaw, a full (correlated) covariance, reset_counter 7,
       quality 55 and a map-frame velocity.
    Result: frame_id LOCAL_FRD (20), child BODY_FRD (12), estimator VISION (2); q equals the
    input [w, x, y, z]; pose_covariance[0, 6, 11] are the x/y/z variances and [1] the xy
    covariance; [20] the yaw variance (unchanged by a pure yaw about the map z); velocity is the
    map velocity in body axes; velocity_covariance[0] NaN; rates NaN.
    """
    ls = linked()
    q = list(rot_to_quat(quat_to_rot([math.cos(0.2618), 0, 0, math.sin(0.2618)])))
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6)) * 0.01
    cov = A @ A.T
    stamp = ls.clock.now_ns() - 5_000_000
    msg = vision_pose(stamp, p=[0.1, -0.2, -0.9], q=q, cov=list(cov.ravel()), reset_counter=7, quality=55)
    msg["v"] = [1.0, 0.0, 0.0]
    ls.send_to_autopilot(ls.core.on_vision_pose(msg))
    ls.run(0.1, dt_s=0.005)
    odo = ls.peer.of_type("ODOMETRY")[-1].msg
    assert (odo.frame_id, odo.child_frame_id, odo.estimator_type) == (20, 12, 2)
    assert odo.reset_counter == 7 and odo.quality == 55
    np.testing.assert_allclose(odo.q, q, atol=1e-6)
    np.testing.assert_allclose([odo.x, odo.y, odo.z], [0.1, -0.2, -0.9], atol=1e-6)
    pc = odo.pose_covariance
    np.testing.assert_allclose(
        [pc[0], pc[6], pc[11], pc[1], pc[2]],
        [cov[0, 0], cov[1, 1], cov[2, 2], cov[0, 1], cov[0, 2]],
        rtol=1e-5,
    )
    np.testing.assert_allclose(pc[20], cov[5, 5], rtol=1e-5)
    np.testing.assert_allclose(
        [odo.vx, odo.vy, odo.vz], [math.cos(0.5236), -math.sin(0.5236), 0.0], atol=1e-5
    )
    assert math.isnan(odo.velocity_covariance[0]) and math.isnan(odo.rollspeed)


def test_north_aligned_map_is_sent_as_ned() -> None:
    """north_aligned: true -> frame_id MAV_FRAME_LOCAL_NED (1)."""
    ls = linked(Config(north_aligned=True))
    ls.send_to_autopilot(ls.core.on_vision_pose(vision_pose(ls.clock.now_ns())))
    ls.run(0.05, dt_s=0.005)
    assert ls.peer.of_type("ODOMETRY")[-1].msg.frame_id == mavlink.MAV_FRAME_LOCAL_NED


def _euler_of(R: np.ndarray) -> np.ndarray:
    """Independent Euler ZYX (scipy) for the Jacobian check."""
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return np.array([roll, pitch, yaw])


@pytest.mark.parametrize("rpy_deg", [(0, 0, 0), (10, -5, 120), (-25, 30, -70), (5, 60, 10), (-40, -84, -150)])
def test_rotation_covariance_matches_euler_finite_differences(rpy_deg: tuple[float, float, float]) -> None:
    """The map-axis -> roll/pitch/yaw covariance equals J C J^T with J from finite differences.

    1. Build J numerically: perturb R by exp(eps e_i) on the left (map axes) and difference
       scipy's ZYX Euler angles.
    2. Convert a random full 6x6 covariance with the bridge.
    Result: the bridge's 21 entries equal the upper triangle of T C T^T, T = diag(I, J_fd)
    (relative 1e-5); and our euler_zyx matches scipy's.
    """
    from scipy.spatial.transform import Rotation

    roll, pitch, yaw = np.radians(rpy_deg)
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(euler_zyx(R), [roll, pitch, yaw], atol=1e-12)
    eps = 1e-6
    J = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        Rp = Rotation.from_rotvec(d).as_matrix() @ R
        Rm = Rotation.from_rotvec(-d).as_matrix() @ R
        diff = _euler_of(Rp) - _euler_of(Rm)
        diff = (diff + np.pi) % (2 * np.pi) - np.pi
        J[:, i] = diff / (2 * eps)
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    C = A @ A.T * 1e-3
    T = np.eye(6)
    T[3:, 3:] = J
    expected = T @ C @ T.T
    got = urt_to_matrix(pose_covariance_urt(list(C.ravel()), rot_to_quat(R)))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-12)
    assert [k for k, (i, j) in enumerate(UPPER_TRIANGLE) if i == j] == [0, 6, 11, 15, 18, 20]


BAD_POSES: list[tuple[str, dict[str, Any], str]] = [
    ("valid false", {"valid": False}, "invalid"),
    ("quality -1", {"quality": -1}, "failed"),
    ("nan covariance", {"cov": [math.nan] + [0.0] * 35}, "bad_cov"),
    ("inf covariance", {"cov": [math.inf] * 36}, "bad_cov"),
    ("negative variance", {"cov": list(np.diag([-1.0, 1, 1, 1, 1, 1]).ravel())}, "bad_cov"),
    ("asymmetric covariance", {"cov": [0.0, 1.0] + [0.0] * 34}, "bad_cov"),
    ("short covariance", {"cov": [0.0] * 35}, "bad_cov"),
    ("nan position", {"p": [math.nan, 0.0, 0.0]}, "malformed"),
    ("non-unit quaternion", {"q": [2.0, 0.0, 0.0, 0.0]}, "malformed"),
    ("nan quaternion", {"q": [math.nan, 0.0, 0.0, 0.0]}, "malformed"),
    ("string position", {"p": "1,2,3"}, "malformed"),
    ("boolean in position", {"p": [True, 0.0, 0.0]}, "malformed"),
    ("string in position", {"p": ["1", 0.0, 0.0]}, "malformed"),
    ("position beyond float32", {"p": [1e31, 0.0, 0.0]}, "malformed"),
    ("integer beyond any float", {"p": [10**400, 0.0, 0.0]}, "malformed"),
    ("inf in position", {"p": [0.0, -math.inf, 0.0]}, "malformed"),
    ("missing quality", {"quality": None}, "malformed"),
    ("wrong schema", {"schema": "tagvio.Setpoint/1"}, "malformed"),
    ("pitch 89 deg", {"q": [math.cos(0.7767), 0.0, math.sin(0.7767), 0.0]}, "malformed"),
]


@pytest.mark.parametrize(("name", "change", "reason"), BAD_POSES, ids=[b[0] for b in BAD_POSES])
def test_bad_vision_pose_is_counted_never_forwarded(name: str, change: dict[str, Any], reason: str) -> None:
    """Malformed / invalid / NaN-covariance VisionPose: counted by reason, nothing sent, and the
    next good pose still goes out."""
    ls = linked()
    stamp = ls.clock.now_ns()
    n0 = len(ls.peer.of_type("ODOMETRY"))
    bad = vision_pose(stamp, **change)
    assert ls.core.on_vision_pose(bad) == []
    assert ls.core.stats.counter(f"vo_dropped.{reason}") == 1
    assert ls.core.stats.counter("vo_dropped") == 1
    ls.run(0.1, dt_s=0.005)
    assert len(ls.peer.of_type("ODOMETRY")) == n0
    assert len(ls.core.on_vision_pose(vision_pose(ls.clock.now_ns(), seq=2))) == 1


def test_nan_covariance_is_rejected_by_the_wire_too() -> None:
    """The same NaN covariance never decodes from Zenoh (the Bus counts it as bad_input)."""
    msg = vision_pose(1)
    msg["cov"] = [math.nan] * 36
    with pytest.raises(wire.WireError):
        wire.decode(wire.encode(msg, check=False), "tagvio.VisionPose/1")


def test_stale_duplicate_and_future_poses_are_dropped() -> None:
    """Each pose is forwarded once; old or replayed or future-stamped ones are dropped.

    Result: counters stale, duplicate, future = 1 each; exactly 2 ODOMETRY received.
    """
    ls = linked(Config(max_age_s=0.1))
    now = ls.clock.now_ns()
    n0 = len(ls.peer.of_type("ODOMETRY"))
    first = vision_pose(now - 20_000_000, seq=1)
    assert len(ls.core.on_vision_pose(first)) == 1
    assert ls.core.on_vision_pose(first) == []  # the same message again
    assert ls.core.on_vision_pose(vision_pose(now - 30_000_000, seq=2)) == []  # older than the last one
    assert ls.core.on_vision_pose(vision_pose(now - 200_000_000, seq=3)) == []  # 200 ms old
    assert ls.core.on_vision_pose(vision_pose(now + 2_000_000_000, seq=4)) == []  # 2 s in the future
    ls.send_to_autopilot(ls.core.on_vision_pose(vision_pose(now, seq=5)))
    s = ls.core.stats
    assert s.counter("vo_dropped.duplicate") == 2
    assert s.counter("vo_dropped.stale") == 1 and s.counter("vo_dropped.future") == 1
    assert s.counter("vo_forwarded") == 2
    ls.run(0.5, dt_s=0.005)
    assert len(ls.peer.of_type("ODOMETRY")) - n0 == 1  # the first one went out via the return value only


def test_garbage_truncated_and_foreign_mavlink_are_counted_and_ignored() -> None:
    """Random bytes, cut packets, bad CRCs and another system's traffic never act.

    1. Linked bridge. Feed 200 datagrams of random bytes, 50 truncated TIMESYNC answers,
       a packet with a flipped CRC, and from sysid 2 (a PX4 too): HEARTBEAT, TIMESYNC request,
       ODOMETRY, COMMAND_ACK.
    2. After each truncated datagram feed a valid autopilot ODOMETRY.
    Result: mav_bad, mav_truncated and mav_foreign counted; no reply to the foreign request,
    no Odometry from the foreign system; every valid ODOMETRY after a cut one is published;
    the bridge stays bound to sysid 1 with timesync intact.
    """
    ls = linked()
    core = ls.core
    rng = random.Random(5)
    for _ in range(200):
        out = core.receive(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 80))))
        assert out == [] or all(m["schema"] == "tagvio.Odometry/1" for m in out)
    assert core.stats.counter("mav_bad") > 0
    mav1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    good = bytes(
        mav1.odometry_encode(
            123, 1, 12, 9.0, 9.0, 9.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0.0] * 21, [0.0] * 21, 0, 1, 100
        ).pack(mav1)
    )
    published = 0
    cut_before = core.stats.counter("mav_truncated")  # random bytes may look like a packet start
    for _ in range(50):
        cut = bytes(mav1.timesync_encode(123, 456).pack(mav1))[:7]
        assert core.receive(cut) == []
        out = core.receive(good)
        published += sum(1 for m in out if m["p"] == [9.0, 9.0, 9.0])
    assert published == 50
    assert core.stats.counter("mav_truncated") - cut_before == 50
    flipped = bytearray(good)
    flipped[-1] ^= 0xFF
    bad_before = core.stats.counter("mav_bad")
    assert core.receive(bytes(flipped)) == []
    assert core.stats.counter("mav_bad") == bad_before + 1

    foreign = FakePX4(ls.clock, sysid=2)
    core.take_outgoing()
    for pkt in foreign.tick():
        assert core.receive(pkt) == []
    mav2 = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    assert core.receive(bytes(mav2.timesync_encode(0, 42).pack(mav2))) == []
    assert core.receive(bytes(mav2.command_ack_encode(176, 0, 0, 0, 1, 197).pack(mav2))) == []
    assert core.take_outgoing() == []
    assert core.stats.counter("mav_foreign") >= 5
    assert core.autopilot == (1, 1)
    assert core.status()["timesync_converged"]
    names = ("mav_bad", "mav_truncated", "mav_foreign", "mav_unknown", "mav_rx")
    print("garbage:", {n: core.stats.counter(n) for n in names})


def test_stream_parser_keeps_packets_split_across_reads() -> None:
    """datagram=False (serial): a packet split over two reads is reassembled, not counted cut."""
    clock = SimClock()
    core = BridgeCore(Config(), clock)
    mav1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = bytes(mav1.heartbeat_encode(2, 12, 0, 0, 4).pack(mav1))
    core.receive(hb[:5], datagram=False)
    core.receive(hb[5:], datagram=False)
    assert core.autopilot == (1, 1) and core.stats.counter("mav_truncated") == 0


def test_autopilot_odometry_and_local_position_to_ekf_odometry() -> None:
    """Autopilot telemetry -> tagvio.Odometry/1, stamps mapped back to UNIX time.

    1. Peer streams ODOMETRY (body-frame velocity 1 m/s forward, yaw 90 deg) with time_usec in
       its clock (37 s ahead).
    Result: published Odometry validates; stamp_ns equals the local time when the autopilot
    stamped it within 1 ms (zero jitter link, 2 ms each way); v is rotated to the map
    (+y); pose_var from the covariance diagonal.
    2. Peer stops ODOMETRY, streams LOCAL_POSITION_NED + ATTITUDE_QUATERNION only.
    Result: Odometry from those (no pose_var).
    """
    s = math.sqrt(0.5)
    ls = linked(q=(s, 0.0, 0.0, s), v_body=(1.0, 0.0, 0.0), telemetry_hz=20.0)
    ls.published.clear()
    ls.run(1.0, dt_s=0.005)
    odos = [m for m in ls.published if m.get("pose_var") is not None]
    assert len(odos) >= 15
    for m in odos:
        wire.validate(m, "tagvio.Odometry/1")
        t_local = m["time_usec"] * 1000 - ls.peer.offset_ns
        assert abs(m["stamp_ns"] - t_local) < 1_000_000
    last = odos[-1]
    np.testing.assert_allclose(last["p"], ls.peer.p, atol=1e-6)
    np.testing.assert_allclose(last["v"], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(last["pose_var"], [0.01] * 6, rtol=1e-6)
    assert last["frame"] == "local_frd"

    ls.peer.telemetry_hz = 0.0
    ls.run(1.5, dt_s=0.005)  # the bridge waits 1 s without ODOMETRY before using the pair
    ls.published.clear()
    mav1 = ls.peer.mav
    ms = (ls.peer.now_ns() // 1_000_000) & 0xFFFFFFFF
    ls.down.send([bytes(mav1.attitude_quaternion_encode(ms, s, 0, 0, s, 0, 0, 0).pack(mav1))])
    ls.down.send([bytes(mav1.local_position_ned_encode(ms, 3.0, 4.0, -1.0, 0.5, 0, 0).pack(mav1))])
    ls.run(0.05, dt_s=0.005)
    assert len(ls.published) == 1
    m = wire.validate(ls.published[0], "tagvio.Odometry/1")
    assert m["p"] == [3.0, 4.0, -1.0] and m["v"] == [0.5, 0.0, 0.0] and m.get("pose_var") is None


def test_odometry_loopback_is_not_taken_for_the_ekf() -> None:
    """With MAV_ODOM_LP=1 PX4 echoes our vision as ODOMETRY (estimator_type VISION): ignored, counted."""
    ls = linked(telemetry_hz=0.0)
    mav1 = ls.peer.mav
    us = ls.peer.now_ns() // 1000
    echo = mav1.odometry_encode(
        us, 1, 12, 1.0, 2.0, -1.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0.0] * 21, [0.0] * 21, 0, 2, 80
    )
    assert ls.core.receive(bytes(echo.pack(mav1))) == []
    assert ls.core.stats.counter("ekf_loopback_ignored") == 1


def test_setpoints_stream_at_20hz_with_feed_forward_and_stop_when_stale() -> None:
    """Setpoint -> SET_POSITION_TARGET_LOCAL_NED re-sent at setpoint_hz, stops after the timeout.

    1. One Setpoint every 0.1 s for 2 s, then none.
    Result: >= 10 Hz (about 20 Hz) SET_POSITION_TARGET in the 2 s, type_mask 0 (position,
    velocity, acceleration, yaw, yaw rate all used), fields equal the Setpoint, frame LOCAL_NED,
    targeted at sysid 1 / compid 1; none after setpoint_timeout_s; no COMMAND_LONG (offboard off).
    """
    ls = linked()
    k = [0]

    def every(lk: Any) -> None:
        k[0] += 1
        if k[0] % 20 == 0:
            lk.send_to_autopilot(lk.core.on_setpoint(setpoint(lk.clock.now_ns(), k[0], arm=True)))

    n0 = len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    ls.run(2.0, dt_s=0.005, every=every)
    sps = ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[n0:]
    assert len(sps) >= 2.0 * 10
    span = (sps[-1].t_autopilot_ns - sps[0].t_autopilot_ns) / 1e9
    assert (len(sps) - 1) / span >= 10.0
    m = sps[-1].msg
    assert m.type_mask == 0 and m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert (m.target_system, m.target_component) == (1, 1)
    np.testing.assert_allclose(
        [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate],
        [0.5, 1.0, -1.0, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03, 0.5, 0.05],
        rtol=1e-6,
    )
    n1 = len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    ls.run(1.5, dt_s=0.005)
    assert len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) - n1 <= 0.5 * 20 + 2  # + edge + in flight
    ls.run(0.5, dt_s=0.005)
    n2 = len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    ls.run(0.5, dt_s=0.005)
    assert len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) == n2
    assert ls.peer.of_type("COMMAND_LONG") == []


def test_type_mask_follows_config() -> None:
    """use_velocity/use_acceleration/use_yaw_rate false set the ignore bits (8|16|32, 64|128|256, 2048)."""
    ls = linked(Config(use_velocity=False, use_acceleration=False, use_yaw_rate=False))
    ls.send_to_autopilot(ls.core.on_setpoint(setpoint(ls.clock.now_ns())))
    ls.run(0.05, dt_s=0.005)
    assert ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[-1].msg.type_mask == 56 | 448 | 2048


def _fly(ls: Any, seconds: float, vision: bool = True, **sp_kw: Any) -> None:
    """Setpoints at 10 Hz (and VisionPose at 20 Hz when ``vision``) for ``seconds``."""
    k = [0]

    def every(lk: Any) -> None:
        k[0] += 1
        if k[0] % 20 == 0:
            lk.send_to_autopilot(lk.core.on_setpoint(setpoint(lk.clock.now_ns(), k[0], **sp_kw)))
        if vision and k[0] % 10 == 0:
            lk.send_to_autopilot(lk.core.on_vision_pose(vision_pose(lk.clock.now_ns() - 20_000_000, k[0])))

    ls.run(seconds, dt_s=0.005, every=every)


def test_offboard_handshake_only_when_enabled_and_requested() -> None:
    """Offboard: stream first, then DO_SET_MODE(1, 6), then ARM, each checked by COMMAND_ACK.

    1. offboard false + arm true: 3 s -> no COMMAND_LONG.
    2. offboard true + arm true, but no VisionPose flowing: 3 s -> no COMMAND_LONG (waits);
       then offboard true + arm false (vision flowing): 3 s -> no COMMAND_LONG.
    3. offboard true + arm true: 3 s -> DO_SET_MODE (param1 1 = custom, param2 6 = OFFBOARD)
       after >= offboard_warmup setpoints, then ARM (param1 1), both ACCEPTED; state active;
       the peer is armed in OFFBOARD.
    4. phase land -> one MAV_CMD_NAV_LAND, accepted; state landing; the setpoint stream stops.
    """
    ls = linked()
    _fly(ls, 3.0, arm=True)
    assert ls.peer.of_type("COMMAND_LONG") == []
    ls = linked(Config(offboard=True))
    _fly(ls, 3.0, vision=False, arm=True)
    assert ls.peer.of_type("COMMAND_LONG") == [] and ls.core.offboard_state == "streaming"
    _fly(ls, 3.0, arm=False)
    assert ls.peer.of_type("COMMAND_LONG") == [] and ls.core.offboard_state == "idle"
    _fly(ls, 3.0, arm=True)
    cmds = ls.peer.of_type("COMMAND_LONG")
    assert [c.msg.command for c in cmds] == [
        mavlink.MAV_CMD_DO_SET_MODE,
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    ]
    mode = cmds[0].msg
    assert (mode.param1, mode.param2, mode.target_system, mode.target_component) == (1.0, 6.0, 1, 1)
    assert cmds[1].msg.param1 == 1.0
    sps_before = [
        r
        for r in ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")
        if r.t_autopilot_ns < cmds[0].t_autopilot_ns
    ]
    assert len(sps_before) >= Config().offboard_warmup
    assert ls.peer.acks == [(176, 0), (400, 0)]
    assert ls.core.offboard_state == "active" and ls.peer.armed and ls.peer.main_mode == 6
    _fly(ls, 1.0, arm=True, phase="land")
    cmds = ls.peer.of_type("COMMAND_LONG")
    assert [c.msg.command for c in cmds][2:] == [mavlink.MAV_CMD_NAV_LAND]
    assert ls.core.offboard_state == "landing"
    n = len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    _fly(ls, 0.5, arm=True, phase="land")
    assert len(ls.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) == n


def test_offboard_waits_for_the_autopilots_timesync_answers() -> None:
    """offboard_require_timesync_answers: no handshake before that many TIMESYNC answers.

    PX4 uses our time_usec only after 500 answered round trips; the sim asks at 10 Hz.
    1. Config(offboard=True, offboard_require_timesync_answers=60), linked for 2 s, then
       setpoints + vision for 3 s: about 50 requests answered -> no COMMAND_LONG (streaming).
    2. 3 s more (about 80 answered) -> DO_SET_MODE, then ARM.
    """
    ls = linked(Config(offboard=True, offboard_require_timesync_answers=60))
    _fly(ls, 3.0, arm=True)
    answered = ls.core.stats.counter("timesync_answered")
    assert 30 <= answered < 60, answered
    assert ls.peer.of_type("COMMAND_LONG") == [] and ls.core.offboard_state == "streaming"
    _fly(ls, 3.0, arm=True)
    assert [c.msg.command for c in ls.peer.of_type("COMMAND_LONG")][:2] == [
        mavlink.MAV_CMD_DO_SET_MODE,
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    ]


def test_offboard_refused_is_reported_and_not_retried_forever() -> None:
    """An autopilot that denies OFFBOARD: the bridge stops at 'refused' (counted), until arm toggles."""
    ls = linked(Config(offboard=True))
    real = ls.peer._command

    def deny(m: Any, now: int) -> None:
        ls.peer.last_setpoint_ns = -(10**18)  # PX4 would say: no offboard signal
        real(m, now)

    ls.peer._command = deny  # type: ignore[method-assign]
    _fly(ls, 4.0, arm=True)
    assert ls.core.offboard_state == "refused"
    assert ls.core.stats.counter("offboard_refused") == 1
    assert len(ls.peer.of_type("COMMAND_LONG")) == 1


def test_link_loss_detected_and_reconnected() -> None:
    """No HEARTBEAT for link_timeout_s -> link lost (counted), timesync reset, poses not sent;
    heartbeats back -> link up again and timesync re-converges."""
    ls = linked()
    assert ls.core.link_up
    ls.peer.heartbeats = False
    ls.run(4.0, dt_s=0.005)
    assert not ls.core.link_up and ls.core.stats.counter("link_lost") == 1
    assert not ls.core.status()["timesync_converged"]
    assert ls.core.on_vision_pose(vision_pose(ls.clock.now_ns())) == []
    assert ls.core.stats.counter("vo_dropped.no_autopilot") == 1
    assert ls.core.health_state()[0] == "degraded"
    ls.peer.heartbeats = True
    ls.run(2.5, dt_s=0.005)
    assert ls.core.link_up and ls.core.stats.counter("link_up") == 2
    assert ls.core.status()["timesync_converged"]
    assert len(ls.core.on_vision_pose(vision_pose(ls.clock.now_ns()))) == 1


def test_telemetry_only_peer_binds_once_and_does_not_flap() -> None:
    """Bind on autopilot telemetry (PX4 streams it at 10-100 Hz, HEARTBEAT only at 1 Hz), once.

    1. A peer that never sends HEARTBEAT, telemetry at 20 Hz from 1/1; 37 s clock offset.
    Result: bound and link up on the first telemetry (within a period), timesync converged
    at the burst rate within 0.15 s, a pose goes out stamped in the autopilot clock.
    2. No HEARTBEAT for link_timeout_s after the binding: link lost; the same telemetry then
    does not bind again for 5 s (no flapping: a known component needs a HEARTBEAT).
    3. HEARTBEAT back: link up again.
    """
    ls = make_lockstep(heartbeats=False, telemetry_hz=20.0)
    bound = conv = None
    for _ in range(100):
        ls.step(0.005)
        t = ls.clock.monotonic()
        if bound is None and ls.core.link_up:
            bound = t
        if conv is None and ls.core.status()["timesync_converged"]:
            conv = t
    assert bound is not None and bound <= 0.05 and ls.core.autopilot == (1, 1)
    assert conv is not None and conv - bound <= 0.15
    assert ls.core.stats.counter("telemetry_bind") == 1
    stamp = ls.clock.now_ns() - 1_000_000
    out = ls.core.on_vision_pose(vision_pose(stamp))
    ls.send_to_autopilot(out)
    ls.run(0.02, dt_s=0.005)
    odo = ls.peer.of_type("ODOMETRY")[-1].msg
    assert abs(odo.time_usec - ls.peer.autopilot_time_of(stamp) / 1000) < 1000
    ls.run(3.5, dt_s=0.005)
    assert not ls.core.link_up and ls.core.stats.counter("link_lost") == 1
    unbound = ls.core.stats.counter("mav_unbound")
    ls.run(5.0, dt_s=0.005)
    assert not ls.core.link_up and ls.core.stats.counter("link_up") == 1
    assert ls.core.stats.counter("telemetry_bind") == 1
    assert ls.core.stats.counter("mav_unbound") > unbound + 100
    ls.peer.heartbeats = True
    ls.run(0.5, dt_s=0.005)
    assert ls.core.link_up and ls.core.stats.counter("link_up") == 2


def test_telemetry_bind_only_the_target_component_and_unbind_on_a_non_autopilot_heartbeat() -> None:
    """Telemetry from another component does not bind; a HEARTBEAT saying MAV_AUTOPILOT_INVALID
    from a component bound on its telemetry unbinds it, and its telemetry never binds it again."""
    clock = SimClock()
    core = BridgeCore(Config(), clock)
    gimbal = mavlink.MAVLink(None, srcSystem=1, srcComponent=154)
    core.receive(bytes(gimbal.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(gimbal)))
    assert core.autopilot is None and not core.link_up
    other = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    core.receive(bytes(other.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(other)))
    assert core.autopilot == (1, 1) and core.link_up
    hb = other.heartbeat_encode(mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    core.receive(bytes(hb.pack(other)))
    assert core.autopilot is None and not core.link_up
    assert core.stats.counter("link_unbound") == 1
    clock.advance(0.1)
    core.receive(bytes(other.attitude_encode(100, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(other)))
    assert core.autopilot is None and core.stats.counter("telemetry_bind") == 1


def test_autopilot_clock_step_is_confirmed_at_the_burst_rate_and_poses_held() -> None:
    """The autopilot's clock steps by +1 s (a reboot, or its own time source): a remote jump.

    Result: after the first high-deviation TIMESYNC answer the bridge polls at the burst rate,
    so the jump is confirmed (5 samples) within ~60 ms and timesync re-converges within
    ~0.2 s of the suspicion; poses meanwhile are dropped (jump_suspected, then unsynced), and
    every pose sent after the first suspicious answer carries the right (new) autopilot time.
    """
    ls = linked()
    ls.peer.offset_ns += 1_000_000_000
    sent: list[tuple[float, int, int]] = []  # (t, stamp, time_usec)
    suspected_at = converged_at = None
    for k in range(100):  # 0.5 s, a pose every 20 ms
        ls.step(0.005)
        t = ls.clock.monotonic()
        if suspected_at is None and not ls.core.timesync_trusted:
            suspected_at = t
        if suspected_at is not None and converged_at is None and ls.core.timesync_trusted:
            converged_at = t
        if k % 4 == 0:
            stamp = ls.clock.now_ns() - 5_000_000
            for pkt in ls.core.on_vision_pose(vision_pose(stamp, seq=k)):
                ls.peer.receive(pkt)
                sent.append((t, stamp, ls.peer.of_type("ODOMETRY")[-1].msg.time_usec))
    assert suspected_at is not None and converged_at is not None
    assert ls.core.stats.counter("timesync_jump") == 1
    assert converged_at - suspected_at <= 0.2
    assert ls.core.stats.counter("vo_dropped.jump_suspected") >= 1
    late = [(st, us) for t, st, us in sent if t >= suspected_at]
    assert late and all(abs(us - ls.peer.autopilot_time_of(st) / 1000) < 1000 for st, us in late)


def test_heartbeat_identity() -> None:
    """Our HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, compid 197, sysid = autopilot's."""
    ls = linked(sysid=7)
    hb = ls.peer.of_type("HEARTBEAT")[-1].msg
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (7, 197)


def test_companion_time_domain_sends_unix_stamps_and_answers_with_unix_time() -> None:
    """time_domain companion (MAVROS style): time_usec = UNIX capture us; TIMESYNC answers = UNIX."""
    ls = linked(Config(time_domain="companion"))
    stamp = ls.clock.now_ns() - 1_000_000
    ls.send_to_autopilot(ls.core.on_vision_pose(vision_pose(stamp)))
    ls.run(0.1, dt_s=0.005)
    assert ls.peer.of_type("ODOMETRY")[-1].msg.time_usec == stamp // 1000
    answers = ls.peer.ts_answers
    assert answers
    _ts1, tc1, t_ap = answers[-1]
    assert abs(tc1 - (t_ap - ls.peer.offset_ns)) < 20_000_000


def test_autopilot_time_domain_answers_px4_with_the_autopilot_clock() -> None:
    """time_domain autopilot: our TIMESYNC answers present the autopilot's own clock, so PX4's
    estimate of our offset is ~0 and sync_stamp(time_usec) = time_usec: no double conversion."""
    ls = linked()
    offsets = [tc1 - (ts1 + t3) / 2 for ts1, tc1, t3 in ls.peer.ts_answers[-10:]]
    assert ls.peer.ts_answers and max(abs(o) for o in offsets) < 3_000_000


def test_fuzzed_autopilot_traffic_never_raises_or_emits_invalid_messages() -> None:
    """3000 mutated copies of real autopilot datagrams (byte flips, cuts, random tails), fed as
    datagrams and as a stream: no exception, every published message validates against the
    wire schema, and everything rejected is counted (mav_bad / mav_truncated / mav_unknown)."""
    ls = linked(telemetry_hz=20.0)
    core = ls.core
    samples: list[bytes] = []
    for _ in range(20):
        samples.extend(ls.peer.tick())
        ls.clock.advance(0.05)
    rng = random.Random(11)
    published = 0
    for _ in range(3000):
        b = bytearray(rng.choice(samples))
        op = rng.random()
        if op < 0.4:
            for _ in range(rng.randint(1, 4)):
                b[rng.randrange(len(b))] = rng.getrandbits(8)
        elif op < 0.6:
            b = b[: rng.randrange(1, len(b))]
        elif op < 0.8:
            b += bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 30)))
        for m in core.receive(bytes(b), datagram=rng.random() < 0.7):
            wire.validate(m, "tagvio.Odometry/1")
            published += 1
        core.take_outgoing()
        core.tick()
    s = core.stats
    assert published > 0
    assert s.counter("mav_bad") > 0 and s.counter("mav_truncated") > 0 and s.counter("mav_unknown") > 0
    names = ("mav_bad", "mav_truncated", "mav_unknown", "mav_foreign", "mav_rx")
    print("fuzz:", published, "published,", {n: s.counter(n) for n in names})


def test_after_landing_and_disarm_a_new_arm_request_starts_over() -> None:
    """Flight 1 ends (land, the vehicle disarms, Setpoint.arm false): the handshake resets to idle,
    and a second arm request runs DO_SET_MODE + ARM again."""
    ls = linked(Config(offboard=True))
    _fly(ls, 3.0, arm=True)
    _fly(ls, 1.0, arm=True, phase="land")
    assert ls.core.offboard_state == "landing"
    ls.peer.armed = False  # PX4's COM_DISARM_LAND after touchdown
    _fly(ls, 1.5, arm=False, phase="done")
    assert ls.core.offboard_state == "idle"
    ls.peer.main_mode = 3
    _fly(ls, 3.0, arm=True)
    cmds = [c.msg.command for c in ls.peer.of_type("COMMAND_LONG")]
    assert cmds == [176, 400, 21, 176, 400] and ls.core.offboard_state == "active"


def test_an_autopilot_we_synchronised_never_gets_a_unix_stamp_after_a_link_loss() -> None:
    """After a link loss, poses to an autopilot that had our TIMESYNC answers wait for timesync.

    1. Bridge and a PX4-like peer exchange everything for 1 s: timesync converges and the
       bridge answers the peer's own TIMESYNC requests (its filter now holds our clock).
    2. The peer's HEARTBEATs stop for 4 s (the link watchdog trips at 3 s), then come back, but
       our TIMESYNC requests no longer reach it (a lossy link), so timesync cannot converge.
    3. A pose every 0.1 s for 2 s after the link is back (4 x timesync_wait_s), then the link
       heals.
    Result: during 3 nothing is sent (vo_dropped.unsynced; a UNIX stamp would be 1.7e9 s off
    in the peer's filter), vo_sent_unsynced stays 0; once timesync converges again poses go
    out stamped in the autopilot clock again, with the estimate of before the loss.
    """
    clock = SimClock()
    core = BridgeCore(Config(), clock)
    peer = FakePX4(clock)

    def pump(seconds: float, *, to_peer: bool = True, poses: list[int] | None = None) -> list[bytes]:
        sent: list[bytes] = []
        for k in range(round(seconds / 0.01)):
            clock.advance(0.01)
            for pkt in peer.tick():
                core.receive(pkt)
            out = core.tick()
            if poses is not None and k % 10 == 0:
                stamp = clock.now_ns() - 10_000_000
                poses.append(stamp)
                odo = core.on_vision_pose(vision_pose(stamp, seq=len(poses)))
                sent += odo
                out += odo
            if to_peer:
                for pkt in out:
                    peer.receive(pkt)
        return sent

    pump(1.0)
    assert core.timesync.converged and core.stats.counter("timesync_answered") > 0
    offset_before = core.timesync.offset_ns
    assert offset_before is not None
    peer.heartbeats = False
    pump(4.0, to_peer=False)
    assert core.stats.counter("link_lost") == 1
    peer.heartbeats = True
    stamps: list[int] = []
    assert pump(2.0, to_peer=False, poses=stamps) == []
    assert core.link_up and not core.timesync.converged
    assert core.stats.counter("vo_dropped.unsynced") == len(stamps) == 20
    assert core.stats.counter("vo_sent_unsynced") == 0
    later: list[int] = []
    pump(1.0, poses=later)
    got = [r.msg for r in peer.of_type("ODOMETRY")][-5:]
    assert core.timesync.converged and len(got) == 5
    # the same estimate as before the loss (this zero-delay peer leaves the estimate at the
    # edge of timesync_tolerance_s, 5 ms, both times), and the poses stamped with it
    assert core.timesync.offset_ns is not None and abs(core.timesync.offset_ns - offset_before) < 1_000_000
    truth = [peer.autopilot_time_of(s) // 1000 for s in later[-5:]]
    assert max(abs(m.time_usec - t) for m, t in zip(got, truth, strict=True)) <= 5_000 + 1_000


def _step_when_due(ls: Any, dt_s: float) -> bool:
    """Lockstep.step as the service loop runs it: tick after a delivery or once next_due has come.

    Returns whether the core ticked.
    """
    target = ls.clock.now_ns() + round(dt_s * 1e9)
    got = False
    while (nxt := min(ls.up.next_due(), ls.down.next_due())) <= target:
        ls.clock.set_ns(max(nxt, ls.clock.now_ns()))
        for pkt in ls.down.due():
            ls.published.extend(ls.core.receive(pkt))
            ls.up.send(ls.core.take_outgoing())
            got = True
        for pkt in ls.up.due():
            ls.peer.receive(pkt)
            ls.down.send(ls.peer.take())
    ls.clock.set_ns(target)
    now = ls.clock.monotonic()
    ticked = got or now >= ls.core.next_due(now)
    if ticked:
        ls.up.send(ls.core.tick())
    ls.down.send(ls.peer.tick())
    return ticked


def test_ticking_only_when_due_keeps_every_timer() -> None:
    """A loop that ticks only on data or at next_due sends what a 200 Hz loop sends, with 4x fewer ticks.

    1. Two linked lockstep pairs (no telemetry), 10 s: one ticked every 5 ms, one by _step_when_due.
    Result: the same HEARTBEATs (+-1) and TIMESYNC probes (+-5 %), timesync converged in both
    with offsets within 0.1 ms, under a quarter of the ticks. 2. The peer's heartbeats stop:
    the link is lost after link_timeout_s, as in the 200 Hz loop. 3. A Setpoint: next_due is
    now (the 10 ms stream), and setpoints go out at setpoint_hz.
    """
    every, when_due = linked(telemetry_hz=0.0), linked(telemetry_hz=0.0)
    sent = [len(x.peer.of_type(k)) for x in (every, when_due) for k in ("HEARTBEAT", "TIMESYNC")]
    every.run(10.0, dt_s=0.005)
    ticks = sum(_step_when_due(when_due, 0.005) for _ in range(2000))
    hb = [len(x.peer.of_type("HEARTBEAT")) for x in (every, when_due)]
    ts = [len(x.peer.of_type("TIMESYNC")) for x in (every, when_due)]
    assert abs((hb[0] - sent[0]) - (hb[1] - sent[2])) <= 1 and hb[1] - sent[2] >= 9
    assert (ts[1] - sent[3]) == pytest.approx(ts[0] - sent[1], rel=0.05) and ts[1] - sent[3] >= 90
    s0, s1 = every.core.status(), when_due.core.status()
    assert s0["timesync_converged"] and s1["timesync_converged"]
    assert abs(s0["timesync_offset_ms"] - s1["timesync_offset_ms"]) < 0.1
    assert ticks < 500
    when_due.peer.heartbeats = False
    lost_after = next(
        (k * 0.005 for k in range(1000) if (_step_when_due(when_due, 0.005), not when_due.core.link_up)[1]),
        None,
    )
    assert lost_after is not None and 2.0 <= lost_after <= when_due.core.config.link_timeout_s + 1.05
    stream = linked(telemetry_hz=0.0)
    stream.send_to_autopilot(stream.core.on_setpoint(setpoint(stream.clock.now_ns())))
    now = stream.clock.monotonic()
    assert stream.core.next_due(now) == now
    n0 = len(stream.peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    for _ in range(100):  # 0.5 s
        _step_when_due(stream, 0.005)
    assert len(stream.peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) - n0 >= 9


def test_the_service_loop_reads_at_least_one_step_and_at_most_100_ms() -> None:
    """read_timeout (service.py): a timer due now or past, as a setpoint stream's next_due is,
    gives the 10 ms step (a read of 0 s would spin the loop at a full core); a timer 30 ms
    ahead 30 ms; none for seconds 100 ms."""
    from services.px4bridge.service import IDLE_MAX_S, TICK_S, read_timeout

    stream = linked(telemetry_hz=0.0)
    stream.send_to_autopilot(stream.core.on_setpoint(setpoint(stream.clock.now_ns())))
    now = stream.clock.monotonic()
    assert read_timeout(stream.core.next_due(now), now) == TICK_S == 0.01
    assert read_timeout(now - 5.0, now) == TICK_S
    assert read_timeout(now + 0.03, now) == pytest.approx(0.03)
    assert read_timeout(now + 7.0, now) == IDLE_MAX_S == 0.1
