"""Closed loop in lockstep: VO poses (truth + noise) as ODOMETRY bytes -> sim EKF -> hover.

The peer (sim_helpers.Companion) is a plain pymavlink companion computer; nothing here
reaches into the autopilot except to read truth and the estimate afterwards.
"""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from sim_helpers import DT, Companion, acks, fly, make_sim

from services.sim.quat import wrap_pi, yaw_of
from tagvio.geometry import unit_quat_to_rot

SIGMA = 0.01  # VO noise, m (per axis)
HOVER = (1.0, 1.0, -1.0)  # 1 m above the floor (map frame z down)
# the closed loop needs no telemetry; fewer streams keep the test fast (streams: test_sim_mavlink)
LEAN_STREAMS = {"HEARTBEAT": 1.0, "TIMESYNC": 10.0, "LOCAL_POSITION_NED": 5.0}


def _takeoff(vehicle: str, **cfg: object):
    clock, ap, ep = make_sim(vehicle=vehicle, record_hz=50, stream_rates_hz=LEAN_STREAMS, **cfg)
    peer = Companion(clock, vo_sigma=SIGMA)
    fly(clock, ap, ep, peer, 1.0, setpoint=HOVER)  # EKF starts on VO, setpoints stream
    peer.send(peer.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6))
    peer.send(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    return clock, ap, ep, peer


def _errors(ap, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    rows = [h for h in ap.history if t0 <= h["t_s"] < t1]
    ekf_err = np.array([np.linalg.norm(h["ekf_p"] - h["truth_p"]) for h in rows])
    hover_err = np.array([np.linalg.norm(h["truth_p"] - np.array(HOVER)) for h in rows])
    return ekf_err, hover_err


@pytest.mark.slow
@pytest.mark.parametrize("vehicle", ["qr01", "hr01"])
def test_hover_on_vo_then_vision_loss_failsafe(vehicle: str) -> None:
    """1. Stream VO (sigma 1 cm, 31 Hz) and 1 m setpoints; OFFBOARD + arm over MAVLink.
    2. Hover 10 s: the EKF error against truth stays under 3 x the VO noise.
    3. Stop VO (setpoints continue): the EKF dead-reckons and drifts away from truth,
       its position becomes invalid after EKF2_NOAID_TOUT, the commander switches to
       DESCEND (position-loss failsafe), the vehicle lands and disarms.
    4. VO resumes: the EKF restarts vision fusion with a reset and is back within 3 sigma.
    Result: numbers as asserted; both commands ACCEPTED; STATUSTEXTs report the failsafe.
    """
    clock, ap, ep, peer = _takeoff(vehicle)
    fly(clock, ap, ep, peer, 8.0, setpoint=HOVER)
    assert acks(peer, mav.MAV_CMD_DO_SET_MODE) == [mav.MAV_RESULT_ACCEPTED]
    assert acks(peer, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_ACCEPTED]
    assert ap.status()["mode"] == "OFFBOARD" and ap.armed
    ekf_err, hover_err = _errors(ap, 4.0, 9.0)
    rms = float(np.sqrt(np.mean(ekf_err**2)))
    print(f"{vehicle}: EKF error rms {rms * 100:.2f} cm, max {ekf_err.max() * 100:.2f} cm; "
          f"hover error rms {np.sqrt(np.mean(hover_err**2)) * 100:.1f} cm")  # fmt: skip
    assert rms < 3 * SIGMA
    assert np.sqrt(np.mean(hover_err**2)) < 0.10  # holds 1 m within 10 cm (flies on the EKF)

    t_loss = ap.time_s()
    fly(clock, ap, ep, peer, 10.0, setpoint=HOVER, vo_on=lambda t: False)
    drift, _ = _errors(ap, t_loss, t_loss + 5.0)
    print(f"{vehicle}: drift after 5 s without VO {drift.max() * 100:.1f} cm")
    assert drift.max() > 3 * rms  # dead reckoning drifts
    assert ap.failsafe == "position_loss"
    modes = [h["mode"] for h in ap.history if h["t_s"] >= t_loss]
    assert "DESCEND" in modes
    t_fs = next(h["t_s"] for h in ap.history if h["t_s"] >= t_loss and h["mode"] == "DESCEND")
    cfg = ap.cfg
    assert cfg.ekf.noaid_tout_s <= t_fs - t_loss <= cfg.ekf.noaid_tout_s + cfg.com_pos_fs_delay + 0.2
    assert ap.truth()["on_ground"] and not ap.armed  # landed and disarmed itself
    resets = ap.ekf.counters.ev_resets
    fly(clock, ap, ep, peer, 1.0)  # vision is back: fusion restarts with a reset to vision
    assert ap.ekf.counters.ev_resets == resets + 1
    assert np.linalg.norm(ap.ekf_state()["p"] - ap.truth()["p"]) < 3 * SIGMA
    texts = [(m.severity, m.text) for m in peer.received if m.get_type() == "STATUSTEXT"]
    assert (mav.MAV_SEVERITY_CRITICAL, "mode OFFBOARD -> DESCEND (local position invalid)") in texts
    assert texts[-1][1] == "disarmed (landed)"


@pytest.mark.slow
def test_offboard_loss_lands() -> None:
    """1. Hover on VO in OFFBOARD. 2. Stop the setpoints (VO continues).
    Result: after COM_OF_LOSS_T the commander switches to LAND (COM_OBL_ACT = land), the
    vehicle lands at its position and disarms; the EKF keeps tracking truth meanwhile.
    """
    clock, ap, ep, peer = _takeoff("qr01")
    fly(clock, ap, ep, peer, 5.0, setpoint=HOVER)
    t_stop = ap.time_s()
    fly(clock, ap, ep, peer, 5.5, setpoint=HOVER, sp_on=lambda t: t < t_stop)
    assert ap.failsafe == "offboard_loss"
    t_last = ap.offboard_sp_t  # the last setpoint the autopilot got
    assert t_last is not None
    t_land = next(h["t_s"] for h in ap.history if h["t_s"] >= t_stop and h["mode"] == "LAND")
    assert ap.cfg.com_of_loss_t <= t_land - t_last <= ap.cfg.com_of_loss_t + 0.05
    tr = ap.truth()
    assert tr["on_ground"] and not ap.armed
    assert np.linalg.norm(tr["p"][:2] - np.array(HOVER[:2])) < 0.15  # landed where it hovered
    err, _ = _errors(ap, t_stop, ap.time_s())
    assert err.max() < 5 * SIGMA


def test_step_is_deterministic_and_dt_independent() -> None:
    """The same seed and inputs give the same flight; stepping 4 ms or 2 x 2 ms is identical."""
    outs = []
    for split in (1, 2):
        clock, ap, _ = make_sim(vehicle="qr01")
        ap.arm(True, force=True)
        for _ in range(250):
            for _ in range(split):
                clock.advance(DT / split)
                ap.step(DT / split)
        outs.append(ap.truth()["p"])
    assert np.array_equal(outs[0], outs[1])


@pytest.mark.slow
def test_yaw_rate_setpoint_then_nav_land() -> None:
    """1. Hover on VO in OFFBOARD at 1 m.
    2. 2 s of setpoints with position + yaw_rate 0.5 rad/s (yaw ignored in type_mask).
    3. COMMAND_LONG NAV_LAND.
    Result: heading turned by ~1 rad (truth); NAV_LAND ACCEPTED, HEARTBEAT reports AUTO/LAND
    (4/6), the vehicle lands and disarms itself.
    """
    clock, ap, ep, peer = _takeoff("qr01")
    fly(clock, ap, ep, peer, 3.0, setpoint=HOVER)
    yaw0 = yaw_of(ap.truth()["q"])
    mask = 0b010111111000  # position + yaw rate; velocity, acceleration, yaw ignored

    def yaw_rate_sp(t: float) -> None:
        if round(t / DT) % 10 == 0:
            peer.send(
                peer.mav.set_position_target_local_ned_encode(
                    0, 1, 1, 1, mask, *HOVER, 0, 0, 0, 0, 0, 0, 0, 0.5
                )
            )

    fly(clock, ap, ep, peer, 2.0, each=yaw_rate_sp)
    turned = wrap_pi(yaw_of(ap.truth()["q"]) - yaw0)
    print(f"turned {turned:.3f} rad in 2 s at 0.5 rad/s")
    assert turned == pytest.approx(1.0, abs=0.15)
    yaw_now = yaw_of(ap.truth()["q"])
    peer.send(peer.command(mav.MAV_CMD_NAV_LAND))
    fly(clock, ap, ep, peer, 0.5, setpoint=None)
    assert acks(peer, mav.MAV_CMD_NAV_LAND) == [mav.MAV_RESULT_ACCEPTED]
    hb = [m for m in peer.received if m.get_type() == "HEARTBEAT"][-1]
    assert ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF) == (4, 6)
    fly(clock, ap, ep, peer, 5.0, setpoint=None)
    assert ap.truth()["on_ground"] and not ap.armed
    assert abs(wrap_pi(yaw_of(ap.truth()["q"]) - yaw_now)) < 0.1  # heading held while landing


@pytest.mark.slow
def test_hover_in_wind_leans_into_it() -> None:
    """Air moving at 2 m/s towards +x pushes a hovering vehicle towards +x (drag).
    Result: the velocity integrator holds the hover point within 10 cm, and the thrust
    vector (body -z) leans towards -x, against the drag.
    """
    clock, ap, ep, peer = _takeoff("qr01", wind_mps=(2.0, 0.0, 0.0))
    fly(clock, ap, ep, peer, 8.0, setpoint=HOVER)
    tr = ap.truth()
    assert np.linalg.norm(tr["p"] - np.array(HOVER)) < 0.10
    thrust_dir = -unit_quat_to_rot(tr["q"])[:, 2]  # thrust acts along body -z
    assert thrust_dir[0] < -0.01  # leaning against the +x drag


@pytest.mark.slow
def test_arm_in_hold_and_nav_takeoff() -> None:
    """NAV_TAKEOFF while disarmed is rejected; armed in HOLD it climbs MIS_TAKEOFF_ALT (1 m)
    above the start and switches to HOLD there."""
    clock, ap, ep = make_sim(record_hz=50, stream_rates_hz=LEAN_STREAMS)
    peer = Companion(clock, vo_sigma=SIGMA)
    fly(clock, ap, ep, peer, 1.0)
    peer.send(peer.command(mav.MAV_CMD_NAV_TAKEOFF))
    peer.send(peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    peer.send(peer.command(mav.MAV_CMD_NAV_TAKEOFF))
    fly(clock, ap, ep, peer, 6.0)
    assert acks(peer, mav.MAV_CMD_NAV_TAKEOFF) == [
        mav.MAV_RESULT_TEMPORARILY_REJECTED,
        mav.MAV_RESULT_ACCEPTED,
    ]
    modes = [h["mode"] for h in ap.history]
    assert "TAKEOFF" in modes and modes[-1] == "HOLD"
    start_z = -ap.vp.dynamics.ground_clearance_m
    assert ap.truth()["p"][2] == pytest.approx(start_z - ap.cfg.mis_takeoff_alt, abs=0.1)
