"""What a killed service did to the flight, read from its recording (apps/experiment/faults.py).

Steps: a recording built by hand on one clock: truth still at (0, 0, -1) at 100 Hz; the
autopilot's ekf/odometry equal to it, except 5 cm off from t = 10 s on; valid VisionPoses at
20 Hz throughout. px4bridge, the only path of ekf/odometry, is killed at 5 s, restarted at 5.5 s,
and its first ekf/odometry comes 3.3 s after the restart (a slow start on a busy core: the case
that left the EKF error unmeasured in a one-core run of test_kills_mid_flight).
Result: the window runs to AFTER_S after the bridge is back, so it holds the EKF samples from
8.8 s on and their 5 cm error; the window before the kill (as long) holds no error.
"""

from __future__ import annotations

from typing import Any

import pytest

from apps.experiment.faults import AFTER_S, outcomes
from tagvio import keys

S = 1_000_000_000


def _recording(back_ns: int) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Truth, ekf/odometry (none from the kill at 5 s until ``back_ns``) and VisionPoses, 0-20 s."""
    truth, ekf, vo = [], [], []
    for i in range(2001):
        t = i * S // 100
        truth.append((t, {"stamp_ns": t, "p": [0.0, 0.0, -1.0]}))
        if t < 5 * S or t >= back_ns:
            ekf.append((t, {"stamp_ns": t, "p": [0.05 if t >= 10 * S else 0.0, 0.0, -1.0]}))
        if i % 5 == 0:
            vo.append((t + S // 50, {"stamp_ns": t, "valid": True}))
    return {keys.truth(): truth, keys.ekf_odometry(): ekf, keys.vo(name="main"): vo}


def test_a_slow_bridge_restart_still_measures_the_ekf_error_after_it_is_back() -> None:
    back = int(8.8 * S)
    event = {"service": "px4bridge", "at_s": 5.0, "kill_ns": 5 * S, "restart_ns": int(5.5 * S)}
    (res,) = outcomes(_recording(back), [event])
    assert res["first_output_s"] == pytest.approx(3.3)
    assert back + AFTER_S * S > 10 * S  # the 5 cm part lies inside the window, after the bridge is back
    assert res["ekf_err_max_m"] == pytest.approx(0.05)
    assert res["ekf_err_max_before_m"] == pytest.approx(0.0)
    assert res["vo_gap_s"] == pytest.approx(0.05)  # the estimator went on; only the bridge was gone
    assert res["failsafes"] == []


def test_vision_back_is_the_restarted_bridges_first_health_with_odometry_going_out() -> None:
    """The bridge restarted at 5.5 s: Health at 6.5 s (link up, no ODOMETRY yet) and 7.5 s (ODOMETRY
    going out): vision reached the autopilot again 2.0 s after the restart; the killed
    process's own Health (before the kill, ODOMETRY going out) does not count."""
    rec = _recording(int(6.0 * S))

    def health(t: float, rate: float) -> tuple[int, dict[str, Any]]:
        return int(t * S), {"service": "px4bridge", "rates_hz": {"odometry_out": rate, "ekf_out": 20.0}}

    rec[keys.health(service="px4bridge")] = [health(4.5, 20.0), health(6.5, 0.0), health(7.5, 12.0)]
    event = {"service": "px4bridge", "at_s": 5.0, "kill_ns": 5 * S, "restart_ns": int(5.5 * S)}
    (res,) = outcomes(rec, [event])
    assert res["vision_back_s"] == pytest.approx(2.0)
    rec[keys.health(service="px4bridge")] = [health(4.5, 20.0), health(6.5, 0.0)]
    assert outcomes(rec, [event])[0]["vision_back_s"] is None  # never back in the recording


def test_a_service_never_restarted_is_measured_from_its_kill() -> None:
    event = {"service": "px4bridge", "at_s": 5.0, "kill_ns": 5 * S}
    (res,) = outcomes(_recording(int(30 * S)), [event])  # the bridge never came back
    assert res["restarted"] is False and res["first_output_s"] is None
    assert res["ekf_err_max_m"] is None  # no EKF sample after the kill: nothing to measure
    assert res["ekf_err_max_before_m"] == pytest.approx(0.0)
