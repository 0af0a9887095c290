"""PX4 SITL flying our simulated vehicle (px4-hil, simulator_mavlink) against our own autopilot; skipped without PX4.

One PX4 run and one run of our simulator, the same 26 s scenario (about 3 min on 2 quiet cores).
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
