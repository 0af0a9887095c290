"""A flight that never flies fails; the vehicle presets fly as they are.

A scenario as DESIGN.md section 5 allows it (map, vehicle preset, its own camera, a short
trajectory; no vehicle_overrides, no launch) must take off; the same with the landing gear
cut to the old 0.15 m (HR01's camera then 5 cm above the mat, no whole tag in view) must
make ``tagvio experiment`` exit 1 with the cause and the fix.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from apps import experiment
from apps.experiment.flightcheck import flight_failure

REPO = Path(__file__).resolve().parents[2]
SHORT = {"test": 2, "MotionStart": 3.0, "Tmotion": 1.0, "Trest": 1.5, "StartingPoint": [2.45, 1.725, -0.8]}


def _scenario(tmp_path: Path, **extra: object) -> Path:
    doc = {
        "name": "plain",
        "map": str(REPO / "configs/maps/seed-737.yaml"),
        "vehicle": "hr01",
        "camera": {"width": 720, "height": 480, "fx": 600, "fy": 600, "cx": 360, "cy": 240,
                   "dist": [0, 0, 0, 0, 0], "rate_hz": 20, "noise_sigma": 2.0, "max_blur_samples": 2},
        "trajectory": SHORT,
        "estimator": "multitag",
        "seed": 1,
        **extra,
    }  # fmt: skip
    p = tmp_path / "scn.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.slow
def test_a_vehicle_preset_without_overrides_flies(tmp_path: Path) -> None:
    """HR01 as shipped, no overrides, no launch: exit 0, poses on nearly every frame, the EKF tracks."""
    out = tmp_path / "out"
    assert experiment.main([str(_scenario(tmp_path)), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["availability"] >= 0.95 and m["ekf"]["rmse_m"] < 0.05, m


@pytest.mark.slow
def test_a_flight_that_never_arms_exits_nonzero_with_cause_and_fix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Landing gear 0.15 m: the camera sees no whole tag on the ground; exit 1, 'never armed' + the fix."""
    scn = _scenario(tmp_path, vehicle_overrides={"dynamics": {"ground_clearance_m": 0.15}})
    assert experiment.main([str(scn), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "plain: the vehicle never armed" in err and "ground_clearance_m" in err, err


def _truth(zs: list[float], armed: bool = True) -> list[dict[str, object]]:
    return [{"armed": armed, "p": [0.0, 0.0, z]} for z in zs]


def test_flight_failure_names_each_cause() -> None:
    """The pure check: never armed, armed but on the ground, flew without a pose, flew fine."""
    flew = {"availability": 0.9, "frames": 100, "poses": 90}
    assert "never armed" in str(flight_failure("s", flew, _truth([-0.35, -0.35], armed=False)))
    assert "never left the ground (it rose 0.02 m)" in str(flight_failure("s", flew, _truth([-0.35, -0.37])))
    blind = {"availability": 0.0, "frames": 100, "poses": 0}
    assert "no camera frame gave a vision pose" in str(flight_failure("s", blind, _truth([-0.35, -0.8])))
    assert flight_failure("s", flew, _truth([-0.35, -0.8, -0.35])) is None
    assert "no simulator truth" in str(flight_failure("s", flew, []))
