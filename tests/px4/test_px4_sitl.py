"""Against real PX4 v1.17 SITL (PX4_SITL_DIR, or ../shared/px4-sitl beside the clone); skipped without it.

Two PX4 runs, about 1.5 min together: ``tagvio px4 params`` against PX4's own parameter
protocol, and a short hover flight through the whole live stack (camera from SIH's truth,
detector, multitag, px4bridge, offboard) with the estimator killed mid-flight, checked in
PX4's own ULog.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from apps.px4sitl import GCS_REMOTE_PORT, Px4Sitl, find_sitl_dir

SITL = find_sitl_dir()
if SITL is None:
    pytest.skip(
        "PX4 SITL tests skipped: set PX4_SITL_DIR (a dir with bin/px4 and etc/) or put it at ../shared/px4-sitl",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
PARAMS = REPO / "configs" / "px4" / "qr01-sih.params"

pytestmark = pytest.mark.slow
NAV_OFFBOARD, NAV_DESCEND, NAV_LAND = 14, 12, 18


def test_px4_params_sets_reads_back_and_diffs(tmp_path: Path) -> None:
    """PARAM_SET over MAVLink to PX4, read back, diff.

    Steps: boot PX4 SITL with PX4's defaults; write a file with two EKF2 parameters off their
    defaults (INT32 EKF2_EV_CTRL 11, REAL32 EKF2_EVP_NOISE 0.005), one at its default
    (EKF2_EV_DELAY 0) and one PX4 does not have; ``apply_params`` over PX4's GCS link.
    Result: the two are ``set`` and PX4's shell shows the new values, the default one ``ok``,
    the unknown one ``missing``; a second pass finds everything ``ok`` but the missing one.
    """
    from apps.px4cli import ParamLink, apply_params
    from tagvio.px4params import Param

    wanted = [
        Param("EKF2_EV_CTRL", 11, 6),
        Param("EKF2_EVP_NOISE", 0.005, 9),
        Param("EKF2_EV_DELAY", 0.0, 9),
        Param("TAGVIO_NO_SUCH", 1, 6),
    ]
    sitl = Px4Sitl([], workdir=tmp_path / "px4")
    sitl.start()
    try:
        link = ParamLink(f"udpin:127.0.0.1:{GCS_REMOTE_PORT}", timeout=20.0)
        try:
            rows = {r["name"]: r for r in apply_params(link, wanted, retries=3, dry_run=False)}
            again = {r["name"]: r["status"] for r in apply_params(link, wanted, retries=2, dry_run=True)}
        finally:
            link.close()
        shown = sitl.param("EKF2_EV_CTRL"), sitl.param("EKF2_EVP_NOISE")
    finally:
        sitl.stop()
    assert rows["EKF2_EV_CTRL"]["status"] == "set" and rows["EKF2_EV_CTRL"]["before"] == "0"
    assert rows["EKF2_EVP_NOISE"]["status"] == "set" and rows["EKF2_EVP_NOISE"]["after"] == "0.005"
    assert rows["EKF2_EV_DELAY"]["status"] == "ok"
    assert rows["TAGVIO_NO_SUCH"]["status"] == "missing"
    assert again == {
        "EKF2_EV_CTRL": "ok",
        "EKF2_EVP_NOISE": "ok",
        "EKF2_EV_DELAY": "ok",
        "TAGVIO_NO_SUCH": "missing",
    }
    assert shown[0] == "11" and float(shown[1]) == pytest.approx(0.005)


def test_hover_on_px4_then_vision_loss_failsafe(tmp_path: Path) -> None:
    """A short hover on PX4 SITL through the real stack; then kill -9 of the estimator: PX4 fails safe.

    Steps: ``run_live`` of configs/scenarios/qr01-px4-hover.yaml with the px4-sitl backend
    (configs/px4/qr01-sih.params applied at boot): camera from SIH's truth, detector,
    multitag, px4bridge, offboard take-off to 0.8 m; at t = 10 s the estimator is killed and
    not restarted. Read metrics.json and PX4's own view from its ULog.
    Result: PX4 booted with our parameters, EKF2 fused the vision (cs_ev_pos on, > 100 EV
    samples fused, at most a few rejected), the vehicle flew in OFFBOARD with the EKF within
    15 cm RMSE of SIH's truth (measured 3.5-7 cm, more under load), and after the last vision
    sample PX4 declared a failsafe within 0.2-5 s (measured 2.55 s with EKF2_NOAID_TOUT 3 s:
    2 s of dead reckoning) and switched from OFFBOARD to DESCEND (vision was its only
    position and height); PX4 was shut down with the flight.
    """
    from apps.experiment.live import run_live
    from apps.experiment.scenario import load_scenario

    out = tmp_path / "flight"
    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-px4-hover.yaml")
    m = run_live(scn, out, autopilot="px4-sitl")
    assert "EKF2_EV_CTRL\t11" in (out / "px4.params").read_text()
    px4 = m["px4"]
    assert px4["ev_pos"]["fused"] > 100 and px4["ev_pos"]["rejected"] <= 10, px4["ev_pos"]
    assert px4["aiding_s"]["cs_ev_pos"], px4["aiding_s"]
    assert px4["ekf_vs_truth"]["pos_rmse_m"] < 0.15, px4["ekf_vs_truth"]
    states = [s for _, s in px4["nav_states"]]
    assert NAV_OFFBOARD in states, px4["nav_states"]
    lost = px4["ev_s"]["last"]
    assert m["faults"][0]["service"] == "estimator" and not m["faults"][0]["restarted"]
    assert px4["failsafe_s"], "no failsafe after the vision loss"
    fs_start = px4["failsafe_s"][0][0]
    assert 0.2 < fs_start - lost < 5.0, (lost, px4["failsafe_s"])
    after = [s for t, s in px4["nav_states"] if t >= lost]
    assert after and after[-1] in (NAV_DESCEND, NAV_LAND), px4["nav_states"]
    assert json.loads((out / "metrics.json").read_text())["px4"]["ev_pos"]["fused"] == px4["ev_pos"]["fused"]
    assert not any(p.name().startswith("px4") for p in _children())


def _children() -> list[Any]:
    """Our child processes still alive (PX4 must not outlive the flight)."""
    import psutil

    return [p for p in psutil.Process().children(recursive=True) if p.is_running()]
