"""Against real PX4 v1.17 SITL (PX4_SITL_DIR, or ../shared/px4-sitl beside the clone); skipped without it.

Two PX4 runs, about 1.5 min together: ``tagvio px4 params`` against PX4's own parameter
protocol, and a short hover flight through the whole live stack (camera from SIH's truth,
detector, multitag, px4bridge, offboard) with the estimator killed mid-flight, checked in
PX4's own ULog.
"""

from __future__ import annotations

import json
from pathlib import Path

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


def test_hover_on_px4_with_estimator_killed(tmp_path: Path) -> None:
    """A short hover flight on PX4 SITL through the real stack; the estimator is kill -9'ed mid-hover.

    Steps: ``run_live`` of configs/scenarios/qr01-px4-hover.yaml with the px4-sitl backend
    (our qr01-sih.params applied at boot): take off to 0.8 m, the estimator killed at t = 10 s
    and restarted 1 s later, a 0.3 m step, landing. Read metrics.json and PX4's ULog view.
    Result: PX4 booted with our parameters (EKF2_EV_CTRL 11 in px4.params), EKF2 fused the
    vision (cs_ev_pos on, hundreds of EV samples fused, none rejected), the vehicle flew
    (EKF vs SIH truth RMSE < 10 cm, measured 3-5 cm), and through the 1 s vision gap PX4 stayed
    in OFFBOARD without a failsafe and fused vision again after the restart; PX4 was shut down.
    """
    from apps.experiment.live import run_live
    from apps.experiment.scenario import load_scenario

    out = tmp_path / "flight"
    m = run_live(
        load_scenario(REPO / "configs" / "scenarios" / "qr01-px4-hover.yaml"), out, autopilot="px4-sitl"
    )
    assert "EKF2_EV_CTRL\t11" in (out / "px4.params").read_text()
    assert (out / "px4.ulg").stat().st_size > 100_000
    px4 = m["px4"]
    assert px4["ev_pos"]["fused"] > 200 and px4["ev_pos"]["rejected"] == 0, px4["ev_pos"]
    assert px4["aiding_s"]["cs_ev_pos"], px4["aiding_s"]
    assert px4["ekf_vs_truth"]["pos_rmse_m"] < 0.10, px4["ekf_vs_truth"]
    assert m["ekf"]["rmse_m"] < 0.10
    assert 14 in [s for _, s in px4["nav_states"]]  # OFFBOARD
    assert px4["failsafe_s"] == [], px4["failsafe_s"]
    fault = m["faults"][0]
    assert fault["service"] == "estimator", fault
    assert fault["vo_gap_s"] is not None and 0.8 < fault["vo_gap_s"] < 3.0, fault
    assert json.loads((out / "metrics.json").read_text())["px4"]["ev_pos"]["fused"] == px4["ev_pos"]["fused"]
    assert not any(p.name.startswith("px4") for p in _children())


def _children() -> list[object]:
    """Our child processes still alive (PX4 must not outlive the flight)."""
    import psutil

    return [p for p in psutil.Process().children(recursive=True) if p.is_running()]
