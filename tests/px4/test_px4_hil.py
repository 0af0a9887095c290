"""PX4 SITL flying our simulated vehicle (px4-hil, simulator_mavlink) against our own autopilot; skipped without PX4.

One PX4 run (about 1.5 min on 2 cores) and one run of our simulator, the same short scenario.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from apps.px4sitl import find_sitl_dir

if find_sitl_dir() is None:
    pytest.skip(
        "PX4 SITL tests skipped: set PX4_SITL_DIR (a dir with bin/px4 and etc/) or put it at ../shared/px4-sitl",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow
NAV_OFFBOARD = 14
# A 26 s flight: take-off to 0.8 m, hover, a 0.3 m climb at 10 s, hover, land at 16 s.
SHORT = {
    "test": 2,
    "MotionStart": 10.0,
    "Tmotion": 2.0,
    "Trest": 4.0,
    "StartingPoint": [2.45, 1.725, -0.8],
    "deltaZ": 0.3,
}


def _agree(a: float, b: float) -> bool:
    """Issue 16 item 5: within 30 % or 1 cm, whichever is larger (values in cm)."""
    return abs(a - b) <= max(0.3 * max(abs(a), abs(b)), 1.0)


def test_px4_in_the_loop_agrees_with_our_simulator(tmp_path: Path) -> None:
    """The same scenario flown by our autopilot and by PX4 SITL (HIL), both on our vehicle, IMU, camera, multitag.

    Steps: configs/scenarios/qr01-step.yaml with a short hover-and-climb trajectory, multitag,
    in lockstep: once with our simulator's autopilot, once with PX4 SITL through
    simulator_mavlink (configs/px4/qr01-hil.params; our physics and IMU as HIL_SENSOR, PX4's
    motor outputs back, the ODOMETRY over UDP to PX4's onboard link).
    Result: PX4 flew it in OFFBOARD, fused the vision (EV position fused, few rejections) and
    landed; its EKF RMSE against our truth and the thesis sigma_e agree with our simulator's
    within 30 % or 1 cm, whichever is larger (measured on the full square/step: see the
    px4bridge README); both below 2 cm.
    """
    from apps.experiment.lockstep import run_lockstep
    from apps.experiment.px4hil import hil_flight
    from apps.experiment.scenario import load_scenario

    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-step.yaml").with_(
        trajectory=SHORT, estimator="multitag"
    )
    ours = run_lockstep(scn, tmp_path / "sim").metrics
    px4 = run_lockstep(scn, tmp_path / "hil", flight_cls=hil_flight()).metrics
    view: dict[str, Any] = px4["px4"]
    assert NAV_OFFBOARD in [s for _, s in view["nav_states"]], view["nav_states"]
    assert view["ev_pos"]["fused"] > 200 and view["ev_pos"]["rejected"] <= 10, view["ev_pos"]
    rmse = ours["ekf"]["rmse_m"] * 100, px4["ekf"]["rmse_m"] * 100
    sigma = ours["thesis"]["sigma_e_cm"], px4["thesis"]["sigma_e_cm"]
    assert _agree(*rmse) and _agree(*sigma), (rmse, sigma)
    assert max(rmse + sigma) < 2.0, (rmse, sigma)
    assert (tmp_path / "hil" / "px4.ulg").exists()


def test_offboard_loss_on_px4_lands(tmp_path: Path) -> None:
    """PX4 behaviour the bridge relies on: the setpoint stream stops -> COM_OF_LOSS_T failsafe -> Land.

    Steps: the short hover-and-climb of the test above on PX4 SITL (HIL), but the offboard
    setpoints stop at 12 s of the trajectory (as when the offboard service dies: the bridge
    stops re-sending once its newest Setpoint is older than setpoint_timeout_s). Read PX4's
    ULog: offboard_control_mode (one per received setpoint), vehicle_status.
    Result: PX4 declares the failsafe 1-2.5 s after the last setpoint it received
    (COM_OF_LOSS_T 1 s in configs/px4/qr01-hil.params, plus the bridge's timeout), switches
    OFFBOARD -> AUTO_LAND (COM_OBL_RC_ACT 4: vision still gives it a position), lands on our
    floor and disarms.
    """
    import numpy as np

    from apps.experiment.lockstep import run_lockstep
    from apps.experiment.px4hil import HilFlight
    from apps.experiment.px4ulog import _load
    from apps.experiment.scenario import load_scenario
    from tagvio import keys

    class StopSetpoints(HilFlight):
        stop_ns: int | None = None

        def _tick(
            self, now: int, due: dict[str, int], periods: dict[str, int], setpoints: bool = True
        ) -> None:
            if setpoints and self.stop_ns is None:
                self.stop_ns = now + 12_000_000_000  # the first setpoint tick is the trajectory's start
            super()._tick(now, due, periods, setpoints and self.stop_ns is not None and now < self.stop_ns)

    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-step.yaml").with_(
        trajectory=SHORT, estimator="multitag"
    )
    res = run_lockstep(scn, tmp_path, flight_cls=lambda *a, **k: StopSetpoints(*a, **k))
    t = _load(tmp_path / "px4.ulg", ("offboard_control_mode", "vehicle_status"))
    last_sp = float(t["offboard_control_mode"]["timestamp"][-1]) / 1e6
    vs = t["vehicle_status"]
    ts = vs["timestamp"] / 1e6
    fs = ts[vs["failsafe"].astype(bool)]
    assert len(fs), "no failsafe after the setpoints stopped"
    assert 1.0 <= fs[0] - last_sp <= 2.5, (last_sp, fs[0])
    after = vs["nav_state"][ts >= fs[0]]
    assert after[0] == 18, after[:5]  # NAVIGATION_STATE_AUTO_LAND
    assert (vs["arming_state"][ts > fs[0]] == 1).any(), "did not disarm after landing"
    z_end = float(np.asarray(res.log.per_key[keys.truth()][-1][1]["p"])[2])
    assert z_end > -0.3, z_end  # on the floor (body 0.25 m above it, z down)
