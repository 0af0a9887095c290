"""The simulator's MAVLink endpoint against PX4's rules, byte for byte, in lockstep.

Every message is built with plain pymavlink by the test (sim_helpers.Companion), so the
endpoint is checked against the MAVLink standard, not against itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from sim_helpers import DT, Companion, acks, make_sim

from services.sim.ekf import EkfParams
from tagvio.geometry import unit_quat_to_rot

NAN = math.nan


def _decoded(peer: Companion, kind: str) -> list:
    return [m for m in peer.received if m.get_type() == kind]


def _run(clock, ap, ep, peer: Companion, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        for b in peer.outbox:
            ep.receive(b)
        peer.outbox.clear()
        clock.advance(DT)
        ap.step(DT)
        peer.take(ep.poll_outgoing())


# -- identity, modes, commands ---------------------------------------------------------


@pytest.mark.parametrize(
    ("vehicle", "mav_type"), [("qr01", mav.MAV_TYPE_QUADROTOR), ("hr01", mav.MAV_TYPE_HEXAROTOR)]
)
def test_heartbeat_is_a_px4_autopilot(vehicle: str, mav_type: int) -> None:
    """HEARTBEAT: sysid 1 / compid 1, MAV_AUTOPILOT_PX4, the frame type, PX4 custom_mode.

    Result: HOLD at boot = AUTO (4) / LOITER (3); after OFFBOARD + arm: main mode 6 and
    SAFETY_ARMED in base_mode; COMMAND_ACKs ACCEPTED and addressed to the sender.
    """
    clock, ap, ep = make_sim(vehicle=vehicle)
    peer = Companion(clock)
    _run(clock, ap, ep, peer, 1.2)
    hb = _decoded(peer, "HEARTBEAT")[-1]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav_type
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (hb.custom_mode >> 16) & 0xFF == 4 and (hb.custom_mode >> 24) & 0xFF == 3
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    peer.send(peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6))  # no setpoint stream yet
    _run(clock, ap, ep, peer, 0.1)
    assert acks(peer, mav.MAV_CMD_DO_SET_MODE) == [mav.MAV_RESULT_TEMPORARILY_REJECTED]
    for _ in range(5):
        peer.send(peer.vo_from_truth(ap))
        peer.send(peer.position_setpoint(1.0, 1.0, -1.0))
        _run(clock, ap, ep, peer, 0.1)
    peer.send(peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6))
    peer.send(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    _run(clock, ap, ep, peer, 1.1)
    assert acks(peer, mav.MAV_CMD_DO_SET_MODE)[-1] == mav.MAV_RESULT_ACCEPTED
    assert acks(peer, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_ACCEPTED]
    ack = _decoded(peer, "COMMAND_ACK")[-1]
    assert (ack.target_system, ack.target_component) == (peer.sysid, peer.compid)
    hb = _decoded(peer, "HEARTBEAT")[-1]
    assert (hb.custom_mode >> 16) & 0xFF == 6 and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_arming_refused_without_position_and_unknown_commands_unsupported() -> None:
    """No vision -> no local position -> arming DENIED (PX4 preflight); unknown command UNSUPPORTED."""
    clock, ap, ep = make_sim()
    peer = Companion(clock)
    peer.send(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    peer.send(peer.command(mav.MAV_CMD_DO_SET_SERVO, 1, 1500))
    _run(clock, ap, ep, peer, 0.1)
    assert acks(peer, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_DENIED]
    assert acks(peer, mav.MAV_CMD_DO_SET_SERVO) == [mav.MAV_RESULT_UNSUPPORTED]
    assert not ap.armed


@pytest.mark.parametrize("vel_frame", ["local_ned", "body_frd"])
def test_streams_rates_frames_and_message_interval(vel_frame: str) -> None:
    """Telemetry streams at their configured rates; outgoing ODOMETRY is PX4's (LOCAL_NED,
    child LOCAL_NED with NED velocity, or BODY_FRD with body-axis velocity); SET_MESSAGE_INTERVAL
    changes a rate (ACCEPTED).
    """
    clock, ap, ep = make_sim(odometry_velocity_frame=vel_frame)
    peer = Companion(clock)
    _run(clock, ap, ep, peer, 2.0)
    counts = {
        k: len(_decoded(peer, k)) / 2.0
        for k in ("ODOMETRY", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIGHRES_IMU")
    }
    assert counts == pytest.approx(
        {"ODOMETRY": 30, "ATTITUDE_QUATERNION": 50, "LOCAL_POSITION_NED": 30, "HIGHRES_IMU": 50}, rel=0.1
    )
    # a known estimate (heading east, moving north at 1 m/s), requested on demand
    ap.ekf.x.q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    ap.ekf.x.v = np.array([1.0, 0.0, 0.0])
    ep.receive(peer.pack(peer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_ODOMETRY)))
    od = next(m for m in peer.take(ep.poll_outgoing()) if m.get_type() == "ODOMETRY")
    assert np.allclose(od.q, ap.ekf.x.q, atol=1e-6) and od.time_usec == ap.ekf.t_us
    if vel_frame == "body_frd":
        assert (od.frame_id, od.child_frame_id) == (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD)
        assert np.allclose([od.vx, od.vy, od.vz], [0.0, -1.0, 0.0], atol=1e-6)  # north = body left
        assert np.allclose([od.vx, od.vy, od.vz], unit_quat_to_rot(ap.ekf.x.q).T @ ap.ekf.x.v, atol=1e-6)
    else:
        assert (od.frame_id, od.child_frame_id) == (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED)
        assert np.allclose([od.vx, od.vy, od.vz], [1.0, 0.0, 0.0], atol=1e-6)
    imu = _decoded(peer, "HIGHRES_IMU")[-1]
    assert imu.zacc == pytest.approx(-9.81, abs=0.3)  # at rest: specific force -g on body z (FRD)
    peer.received.clear()
    peer.send(peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 100_000))
    _run(clock, ap, ep, peer, 2.0)
    assert acks(peer, mav.MAV_CMD_SET_MESSAGE_INTERVAL) == [mav.MAV_RESULT_ACCEPTED]
    assert len(_decoded(peer, "ATTITUDE_QUATERNION")) == pytest.approx(20, abs=2)


def test_setpoint_type_mask_is_honoured() -> None:
    """SET_POSITION_TARGET_LOCAL_NED: ignored fields become NaN, others pass; BODY_NED rotates."""
    clock, ap, ep = make_sim(start_yaw_deg=90.0)
    peer = Companion(clock)
    velocity_only = 0b100111000111  # ignore position, acceleration, yaw rate; use yaw
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, velocity_only, 9, 9, 9, 0.5, -0.2, 0.1, 7, 7, 7, 0.3, 0
        )
    )
    _run(clock, ap, ep, peer, 0.02)
    sp = ap.offboard_sp
    assert sp is not None and np.all(np.isnan(sp.pos)) and np.all(np.isnan(sp.acc))
    assert np.allclose(sp.vel, [0.5, -0.2, 0.1]) and sp.yaw == pytest.approx(0.3) and math.isnan(sp.yaw_rate)
    pos_acc = 0b110000111000  # position + acceleration feed-forward, yaw and yaw rate ignored
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, pos_acc, 1, 2, -1, 9, 9, 9, 0.1, 0.2, 0.3, 9, 9
        )
    )
    _run(clock, ap, ep, peer, 0.02)
    sp = ap.offboard_sp
    assert (
        np.allclose(sp.pos, [1, 2, -1]) and np.allclose(sp.acc, [0.1, 0.2, 0.3]) and np.all(np.isnan(sp.vel))
    )
    assert math.isnan(sp.yaw)
    tr = ap.truth()
    peer.send(peer.odometry(tr["p"], tr["q"]))  # the EKF learns its heading (90 deg) from vision
    _run(clock, ap, ep, peer, 0.04)
    body = 0b110111000111
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0, 1, 1, mav.MAV_FRAME_BODY_NED, body, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    _run(clock, ap, ep, peer, 0.02)
    assert np.allclose(ap.offboard_sp.vel, [0.0, 1.0, 0.0], atol=0.05)  # forward = east at the EKF's yaw
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0, 1, 1, mav.MAV_FRAME_GLOBAL, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    _run(clock, ap, ep, peer, 0.02)
    assert ep.counters["setpoint_bad_frame"] == 1


# -- vision input: PX4's ODOMETRY rules -------------------------------------------------


def test_odometry_rules() -> None:
    """LOCAL_FRD/NED + VISION fused; MOCAP routed to mocap; NAIVE drops the covariance;
    ENU converted; unsupported frame / estimator / empty messages counted, not fused;
    VISION_POSITION_ESTIMATE (always NED, Euler) fused.
    """
    clock, ap, ep = make_sim()
    peer = Companion(clock)
    tr = ap.truth()
    p, q = tr["p"], tr["q"]

    def send(msg) -> None:
        peer.send(msg)
        _run(clock, ap, ep, peer, 0.04)

    send(peer.odometry(p, q))
    assert ap.ekf.counters.ev_resets == 1  # the first sample starts fusion (a reset)
    assert np.allclose(ep.last_vision.pos_var, 0.01**2)  # the message's variance ...
    assert np.allclose(ap.ekf._ev_pos_var(ep.last_vision), 0.1**2)  # ... lower-bounded by EKF2_EVP_NOISE
    send(peer.odometry(p, q, frame=mav.MAV_FRAME_LOCAL_NED))
    assert ap.ekf.counters.ev_fused == 1
    fused = ap.ekf.counters.ev_fused
    send(peer.odometry(p + 5.0, q, estimator=mav.MAV_ESTIMATOR_TYPE_MOCAP))
    assert ep.counters["odometry_mocap"] == 1 and ap.ekf.counters.ev_fused == fused
    send(peer.odometry(p, q, estimator=mav.MAV_ESTIMATOR_TYPE_NAIVE))
    assert ep.last_vision.pos_var is None and ep.last_vision.yaw_var is None
    send(peer.odometry(np.array([p[1], p[0], -p[2]]), q, frame=mav.MAV_FRAME_LOCAL_ENU))
    assert np.allclose(ep.last_vision.p, p)
    send(peer.odometry(p, q, frame=mav.MAV_FRAME_BODY_FRD))
    assert ep.counters["odometry_bad_frame"] == 1
    n = ap.ekf.counters.ev_fused
    send(peer.odometry(p, q, estimator=mav.MAV_ESTIMATOR_TYPE_GPS))
    assert ep.counters["odometry_unsupported_estimator"] == 1 and ap.ekf.counters.ev_fused == n
    send(peer.odometry(np.full(3, NAN), [NAN] * 4))
    assert ep.counters["odometry_empty"] == 1
    vpe = peer.mav.vision_position_estimate_encode(clock.now_ns() // 1000, *p, 0.0, 0.0, 0.5, [NAN] * 21, 0)
    send(vpe)
    assert ep.last_vision.source == "vision_position_estimate"
    assert ep.last_vision.q == pytest.approx([math.cos(0.25), 0, 0, math.sin(0.25)])


def test_quality_minimum_and_reset_counter() -> None:
    """EKF2_EV_QMIN rejects low quality; a reset_counter change resets the position to the
    measurement (no filtering), as EKF2 does on an EV reset.
    """
    clock, ap, ep = make_sim(ekf=EkfParams(ev_qmin=50))
    peer = Companion(clock)
    tr = ap.truth()
    peer.send(peer.odometry(tr["p"], tr["q"], quality=20))
    _run(clock, ap, ep, peer, 0.04)
    assert ap.ekf.counters.ev_rejected_quality == 1 and not ap.ekf_state()["aided"]
    for _ in range(10):
        peer.send(peer.odometry(tr["p"], tr["q"], quality=80))
        _run(clock, ap, ep, peer, 0.04)
    assert ap.ekf_state()["aided"] and ap.ekf.counters.ev_resets == 1
    jumped = tr["p"] + np.array([0.3, 0.0, 0.0])  # a filtered fusion would move only part-way
    peer.send(peer.odometry(jumped, tr["q"], quality=80, reset_counter=1))
    _run(clock, ap, ep, peer, 0.012)
    assert ap.ekf.counters.ev_resets == 2
    assert ap.ekf_state()["p"][0] == pytest.approx(jumped[0], abs=0.01)


def test_innovation_gate_rejects_outliers() -> None:
    """A pose 2 m off (same reset_counter) fails the 5-sigma gate and is not fused."""
    clock, ap, ep = make_sim()
    peer = Companion(clock)
    tr = ap.truth()
    for _ in range(10):
        peer.send(peer.odometry(tr["p"], tr["q"]))
        _run(clock, ap, ep, peer, 0.04)
    before = ap.ekf_state()["p"]
    peer.send(peer.odometry(tr["p"] + np.array([2.0, 0.0, 0.0]), tr["q"]))
    _run(clock, ap, ep, peer, 0.04)
    assert ap.ekf.counters.ev_rejected_gate == 1
    assert np.allclose(ap.ekf_state()["p"], before, atol=0.01)


# -- robustness ------------------------------------------------------------------------


def test_garbage_truncated_and_foreign_traffic_never_acted_on(caplog: pytest.LogCaptureFixture) -> None:
    """Random bytes, a bad CRC, a datagram cut short, another system's or target's command,
    our own echo and an ODOMETRY from a system outside peer_sysids are counted, never acted on.
    Result: not armed, no EV fused, no COMMAND_ACK; a well-formed forced arm then works.
    """
    clock, ap, ep = make_sim(peer_sysids=(1, 255))
    peer = Companion(clock)
    rng = np.random.default_rng(3)
    arm = peer.pack(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196))
    bad_crc = bytearray(arm)
    bad_crc[-2] ^= 0xFF
    stranger = Companion(clock, sysid=42)
    echo = Companion(clock, sysid=1, compid=1)
    tr = ap.truth()
    datagrams = [
        rng.integers(0, 256, 300, dtype=np.uint8).tobytes(),
        bytes(bad_crc),
        arm[: len(arm) // 2],  # truncated ...
        peer.pack(peer.mav.heartbeat_encode(18, 8, 0, 0, 4)),  # ... must not eat this one
        peer.pack(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196, target=(7, 1))),
        peer.pack(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196, target=(1, 99))),
        echo.pack(echo.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)),
        stranger.pack(stranger.odometry(tr["p"], tr["q"])),
        b"\xfd\x09\x00\x00",  # a header and nothing else
    ]
    acted = [ep.receive(d) for d in datagrams]
    _run(clock, ap, ep, peer, 0.1)
    assert acted == [0, 0, 0, 1, 0, 0, 0, 0, 0]  # only the heartbeat was handled
    c = ep.counters
    assert c["bad_crc"] >= 1 and c["bad_prefix"] >= 1 and c["truncated"] == 2
    assert c["foreign_target"] == 2 and c["own_echo"] == 1 and c["foreign_system"] == 1
    assert (peer.sysid, peer.compid) in ep.peers
    logged = [r.getMessage() for r in caplog.records if r.name == "tagvio.sim.mavlink"]
    for kind in ("bad_crc", "bad_prefix", "truncated", "foreign_target", "own_echo", "foreign_system"):
        assert sum(f" {kind} " in m for m in logged) == 1, kind  # logged once per kind
    assert not ap.armed and ap.ekf.counters.ev_fused + ap.ekf.counters.ev_resets == 0
    assert acks(peer, mav.MAV_CMD_COMPONENT_ARM_DISARM) == []
    peer.send(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196))
    _run(clock, ap, ep, peer, 0.05)
    assert ap.armed and acks(peer, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_ACCEPTED]


def test_odometry_velocity_fused_in_body_frame() -> None:
    """EV velocity (EKF2_EV_CTRL bit 2): BODY_FRD velocity is rotated by the attitude.

    Heading east (yaw 90 deg), a companion reports 0.5 m/s forward in BODY_FRD while the
    vehicle sits still: the EKF velocity moves towards +east (y), not +north.
    """
    clock, ap, ep = make_sim(start_yaw_deg=90.0)
    peer = Companion(clock)
    tr = ap.truth()
    for _ in range(5):
        peer.send(peer.odometry(tr["p"], tr["q"]))
        _run(clock, ap, ep, peer, 0.04)
    cov = [NAN] * 21
    cov[0] = cov[6] = cov[11] = 0.01
    pose_cov = [NAN] * 21
    pose_cov[0] = pose_cov[6] = pose_cov[11] = 1e-4
    nan = NAN
    msg = peer.mav.odometry_encode(
        clock.now_ns() // 1000, mav.MAV_FRAME_LOCAL_FRD, mav.MAV_FRAME_BODY_FRD, *tr["p"], list(tr["q"]),
        0.5, 0.0, 0.0, nan, nan, nan, pose_cov, cov, 0, mav.MAV_ESTIMATOR_TYPE_VISION, 100,
    )  # fmt: skip
    peer.send(msg)
    _run(clock, ap, ep, peer, 0.02)
    assert ep.last_vision.vel_frame == "body" and ap.ekf.counters.vel_fused == 1
    v = ap.ekf_state()["v"]
    assert v[1] > 0.1 and abs(v[0]) < 0.05


def test_hostile_field_values_never_crash() -> None:
    """Well-formed messages (valid CRC) with NaN/inf/huge values in every field the endpoint
    reads — COMMAND_LONG/INT, ODOMETRY, VISION_POSITION_ESTIMATE, setpoints, TIMESYNC — are
    handled or counted; the simulation keeps stepping and produces finite truth.
    Result: no exception; a NaN-parameter arm (MAVSDK sends NaN for unused params) is a
    normal, non-forced arm request and is ACKed.
    """
    clock, ap, ep = make_sim()
    peer = Companion(clock)
    rng = np.random.default_rng(11)
    specials = [NAN, math.inf, -math.inf, 1e38, -1e38, 0.0]

    def val() -> float:
        return float(rng.choice(specials)) if rng.random() < 0.7 else float(rng.normal(0, 100))

    for _ in range(60):
        msgs = [
            peer.mav.command_long_encode(1, 1, int(rng.choice([176, 400, 21, 22, 511, 512, 520])), 0, *[val() for _ in range(7)]),
            peer.mav.command_int_encode(1, 1, 1, int(rng.choice([176, 400, 21])), 0, 0, *[val() for _ in range(4)], 0, 0, val()),
            peer.mav.odometry_encode(
                int(rng.integers(0, 2**63)), int(rng.choice([1, 20, 16, 21, 12, 99])), int(rng.choice([12, 1, 99])),
                val(), val(), val(), [val() for _ in range(4)], val(), val(), val(), val(), val(), val(),
                [val() for _ in range(21)], [val() for _ in range(21)], int(rng.integers(0, 256)),
                int(rng.choice([0, 1, 2, 3, 6, 4])), int(rng.integers(-128, 128)),
            ),
            peer.mav.vision_position_estimate_encode(int(rng.integers(0, 2**63)), *[val() for _ in range(6)], [val() for _ in range(21)], 0),
            peer.mav.set_position_target_local_ned_encode(0, 1, 1, int(rng.choice([1, 8, 20])), int(rng.integers(0, 4096)), *[val() for _ in range(11)]),
            peer.mav.timesync_encode(int(rng.integers(-(2**62), 2**62)), int(rng.integers(-(2**62), 2**62))),
        ]  # fmt: skip
        for msg in msgs:
            ep.receive(peer.pack(msg))
        clock.advance(DT)
        ap.step(DT)
        peer.take(ep.poll_outgoing())
    tr = ap.truth()
    assert np.all(np.isfinite(tr["p"])) and np.all(np.isfinite(tr["q"]))
    nan_arm = peer.mav.command_long_encode(
        1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, NAN, NAN, NAN, NAN, NAN, NAN
    )
    peer.received.clear()
    ep.receive(peer.pack(nan_arm))
    peer.take(ep.poll_outgoing())
    assert acks(peer, mav.MAV_CMD_COMPONENT_ARM_DISARM) in (
        [mav.MAV_RESULT_DENIED],
        [mav.MAV_RESULT_ACCEPTED],
    )


def _param_values(peer: Companion) -> dict[str, tuple[float, int]]:
    return {m.param_id: (m.param_value, m.param_type) for m in peer.received if m.get_type() == "PARAM_VALUE"}


def test_px4_parameters_read_and_set() -> None:
    """PARAM_REQUEST_LIST lists the simulated PX4 parameters (INT32 bytewise, as PX4);
    PARAM_SET changes the running autopilot (EKF2_EV_DELAY, EKF2_EV_CTRL, COM_OF_LOSS_T);
    a wrong type is refused with the unchanged value; unknown names are counted;
    MAV_ODOM_LP = 1 turns the ODOMETRY stream into the vision loopback (estimator VISION).
    """
    import struct

    clock, ap, ep = make_sim()
    peer = Companion(clock)
    ep.receive(peer.pack(peer.mav.param_request_list_encode(1, 1)))
    peer.take(ep.poll_outgoing())
    values = _param_values(peer)
    assert len(values) == 20 and values["EKF2_EV_DELAY"] == (0.0, 9)
    ctrl_raw, ctrl_type = values["EKF2_EV_CTRL"]
    assert ctrl_type == 6 and struct.unpack("<i", struct.pack("<f", ctrl_raw))[0] == 15

    def int_bits(v: int) -> float:
        return struct.unpack("<f", struct.pack("<i", v))[0]

    peer.received.clear()
    for msg in (
        peer.mav.param_set_encode(1, 1, b"EKF2_EV_DELAY", 80.0, 9),
        peer.mav.param_set_encode(1, 1, b"EKF2_EV_CTRL", int_bits(9), 6),
        peer.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.5, 9),
        peer.mav.param_set_encode(1, 1, b"EKF2_EV_QMIN", 5.0, 9),  # wrong type: INT32 param
        peer.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9),
        peer.mav.param_set_encode(1, 1, b"MAV_ODOM_LP", int_bits(1), 6),
    ):
        ep.receive(peer.pack(msg))
    peer.take(ep.poll_outgoing())
    assert ap.ekf.prm.ev_delay_ms == 80.0 and ap.ekf.prm.ev_ctrl == 9 and ap.cfg.com_of_loss_t == 2.5
    assert (
        ap.ekf.prm.ev_qmin == 0 and ep.counters["param_bad_value"] == 1 and ep.counters["param_unknown"] == 1
    )
    assert _param_values(peer)["EKF2_EV_DELAY"] == (80.0, 9)
    tr = ap.truth()
    peer.received.clear()
    peer.send(peer.odometry(tr["p"] + 0.01, tr["q"], quality=77))
    _run(clock, ap, ep, peer, 0.2)
    odo = [m for m in peer.received if m.get_type() == "ODOMETRY"]
    assert odo and all(m.estimator_type == mav.MAV_ESTIMATOR_TYPE_VISION for m in odo)
    assert odo[0].quality == 77 and odo[0].x == pytest.approx(tr["p"][0] + 0.01, abs=1e-6)
