"""px4bridge core against the real simulator's MAVLink endpoint (services/sim), in lockstep.

The simulator follows PX4's receive rules (Timesync.sync_stamp, offboard checks, arming
checks), so these tests check the bridge against the autopilot it will meet, not against
our own expectations of it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from px4bridge_peer import SimLockstep
from pymavlink.dialects.v20 import common as mavlink

from services.px4bridge.config import Config
from services.sim.config import Config as SimConfig
from tagvio import wire


def _decode(packets: list[bytes], name: str) -> list[Any]:
    parser = mavlink.MAVLink(None)
    out = []
    for p in packets:
        out.extend(m for m in parser.parse_buffer(p) or [] if m.get_type() == name)
    return out


def test_stamps_reach_the_sim_ekf_at_capture_time() -> None:
    """Both ends converge and the EKF gets the vision sample at its capture instant.

    1. Real sim (PX4 timesync rules, convergence window shortened to 50 samples for the
       test), links 1 ms + U(0, 4 ms) each way (PX4's 10 ms RTT gate passes most samples).
    2. 8 s to converge, then VisionPose (truth) at 20 Hz, captured 30 ms before sending.
    Result: our time_usec = capture time in the autopilot clock within 1 ms; the sim fuses each
    sample at sync_stamp(time_usec) = time_usec + its own offset estimate, and that estimate is
    ~0 (|offset| < 5 ms, the residual of PX4's filter) because the bridge answers the
    autopilot's TIMESYNC with the autopilot's own clock: no double conversion. The sim's EKF
    is aided by vision.
    """
    ls = SimLockstep(sim_config=SimConfig(timesync_convergence_window=50), jitter_s=0.004)
    ls.run(8.0)
    assert ls.core.status()["timesync_converged"] and ls.ep.timesync.converged()
    errs_bridge: list[float] = []
    applied: list[tuple[int, int]] = []  # (our time_usec, the sim's VisionSample.t_us)
    k = [0]

    def every(lk: SimLockstep) -> None:
        k[0] += 1
        if k[0] % 12 == 0:
            stamp = lk.clock.now_ns() - 30_000_000
            n = len(lk.sent)
            lk.to_autopilot(lk.core.on_vision_pose(lk.truth_pose(k[0], stamp)))
            (odo,) = _decode(lk.sent[n:], "ODOMETRY")
            errs_bridge.append(odo.time_usec - lk.ap_us_of(stamp))
            sent_us.append(odo.time_usec)
        lv = lk.ep.last_vision
        if lv is not None and sent_us and (not applied or applied[-1][1] != lv.t_us):
            applied.append((sent_us.pop(0), lv.t_us))

    sent_us: list[int] = []
    ls.run(3.0, every=every)
    assert len(errs_bridge) >= 50 and len(applied) >= 50
    assert max(abs(e) for e in errs_bridge) < 1000, max(errs_bridge)
    # The sim fuses at sync_stamp(time_usec) = time_usec + its own (PX4 filter) offset of our
    # clock. Double conversion would put that 1.7e9 s off, arrival-time stamping >= 30 ms
    # late (each pose was captured 30 ms before sending); both are excluded by 5 ms:
    ekf_vs_ours = [t_us - ours for ours, t_us in applied]
    assert max(abs(d) for d in ekf_vs_ours) < 5000, ekf_vs_ours
    assert ls.ap.ekf_state()["aided"]
    print(
        f"sim: bridge stamp err max {max(abs(e) for e in errs_bridge):.0f} us; EKF sample time - ours: "
        f"max {max(abs(d) for d in ekf_vs_ours):.0f} us (the sim's PX4-style filter residual)"
    )


def test_twenty_ms_jitter_against_the_sim() -> None:
    """20 ms of jitter: the bridge's own estimate still maps capture times within 1 ms.

    (PX4's own filter only takes RTT < 10 ms samples and needs 500 of them, so at this jitter
    it stays unconverged for minutes and stamps vision by arrival, as the sim shows.)
    """
    ls = SimLockstep(jitter_s=0.020, seed=4)
    ls.run(12.0)
    assert ls.core.status()["timesync_converged"]
    errs = []
    for i in range(40):
        stamp = ls.clock.now_ns() - 25_000_000
        n = len(ls.sent)
        ls.to_autopilot(ls.core.on_vision_pose(ls.truth_pose(i + 1, stamp)))
        (odo,) = _decode(ls.sent[n:], "ODOMETRY")
        errs.append(odo.time_usec - ls.ap_us_of(stamp))
        ls.run(0.05)
    assert max(abs(e) for e in errs) < 1000
    assert not ls.ep.timesync.converged()


@pytest.mark.slow
def test_closed_loop_offboard_takeoff_hover_land_with_the_sim() -> None:
    """The offboard handshake and setpoint stream fly the real sim (truth as vision).

    1. offboard: true. VisionPose from truth at 25 Hz, Setpoint hover at 1 m above the start
       (z = -1, map z down) with arm true at 10 Hz.
    2. After 10 s: the sim is in OFFBOARD, armed, hovering within 0.15 m of the setpoint; the
       bridge's state is active; ekf/odometry (from the sim's ODOMETRY) matches the sim's EKF.
    3. Setpoint phase land for 8 s: one NAV_LAND, accepted; the sim lands (z within 0.1 m of
       the floor) in LAND and disarms itself (COM_DISARM_LAND).
    """
    ls = SimLockstep(Config(offboard=True))
    start = [float(x) for x in ls.ap.truth()["p"]]
    target = [start[0], start[1], -1.0]
    k = [0]
    phase = ["rest"]

    def every(lk: SimLockstep) -> None:
        k[0] += 1
        if k[0] % 10 == 0:
            lk.to_autopilot(lk.core.on_vision_pose(lk.truth_pose(k[0], lk.clock.now_ns())))
        if k[0] % 25 == 0:
            sp = wire.header("tagvio.Setpoint/1", stamp_ns=lk.clock.now_ns(), seq=k[0], source="test")
            sp.update(p=target, v=[0.0] * 3, a=[0.0] * 3, yaw=0.0, yaw_rate=0.0, phase=phase[0], arm=True)
            lk.to_autopilot(lk.core.on_setpoint(sp))

    ls.run(10.0, every=every)
    st = ls.ap.status()
    assert st["armed"] and st["mode"] == "OFFBOARD", (st, ls.core.status())
    assert ls.core.offboard_state == "active"
    z = ls.ap.truth()["p"][2]
    assert abs(z - -1.0) < 0.15, z
    odo = [m for m in ls.published if m.get("pose_var") is not None][-1]
    np.testing.assert_allclose(odo["p"], ls.ap.ekf_state()["p"], atol=0.05)
    phase[0] = "land"
    ls.run(8.0, every=every)
    cmds = [c.command for c in _decode(ls.sent, "COMMAND_LONG")]
    assert cmds.count(mavlink.MAV_CMD_NAV_LAND) == 1
    assert cmds[:2] == [mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM] or (
        mavlink.MAV_CMD_DO_SET_MODE in cmds and mavlink.MAV_CMD_COMPONENT_ARM_DISARM in cmds
    )
    assert ls.core.stats.counter(f"command_ack.{mavlink.MAV_CMD_NAV_LAND}.0") == 1
    assert ls.core.offboard_state == "landing"
    st = ls.ap.status()
    assert st["landed"] and not st["armed"], st  # landed, then auto-disarmed
    floor_z = -ls.ap.vp.dynamics.ground_clearance_m  # body origin on its landing gear
    assert ls.ap.truth()["p"][2] > floor_z - 0.1  # on the floor
    assert any("-> LAND" in text for _, text in ls.ap.events.items)
    assert math.isfinite(odo["stamp_ns"])
