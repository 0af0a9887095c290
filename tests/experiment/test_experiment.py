"""tagvio experiment end to end in lockstep on a short flight; scenario parsing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from services.recorder.mcapio import iter_recording
from tagvio import experiment, keys
from tagvio.errors import ConfigError
from tagvio.experiment.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
SHORT = {"test": 2, "MotionStart": 3.0, "Tmotion": 1.0, "Trest": 1.5, "StartingPoint": [2.45, 1.725, -0.8]}


def _short_scenario(tmp_path: Path) -> Path:
    doc = yaml.safe_load((REPO / "configs" / "scenarios" / "qr01-hover.yaml").read_text())
    doc["trajectory"] = SHORT
    doc["name"] = "short"
    p = tmp_path / "short.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.parametrize("name", ["qr01-square", "qr01-step", "hr01-square", "hr01-step", "qr01-hover"])
def test_shipped_scenarios_parse(name: str) -> None:
    scn = load_scenario(REPO / "configs" / "scenarios" / f"{name}.yaml")
    assert scn.rate_hz == 20 and scn.map_path.exists()
    assert scn.camera_model().width == 720 and scn.effects().noise_sigma == 2.0
    traj = scn.trajectory_params()
    assert traj.name == name.split("-")[1]


def test_bad_scenario_names_the_key(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("map: configs/maps/seed-737.yaml\nvehicle: qr01\ncamera: {width: 10}\ntrajectory: x.yaml\n")
    with pytest.raises(ConfigError, match="camera needs"):
        load_scenario(p)
    p.write_text("map: nowhere.yaml\nvehicle: qr01\ncamera: {width: 1, height: 1, fx: 1}\ntrajectory: x\n")
    with pytest.raises(ConfigError, match="nowhere.yaml"):
        load_scenario(p)
    p.write_text("map: configs/maps/seed-737.yaml\nvehicle: qr01\ncamera: {width: 1, height: 1, fx: 1}\n"
                 "trajectory: x\nspeed: 3\n")  # fmt: skip
    with pytest.raises(ConfigError, match="speed"):
        load_scenario(p)


@pytest.mark.slow
def test_lockstep_flight_is_complete_and_deterministic(tmp_path: Path) -> None:
    """1. fly a 8 s take-off / step / land in lockstep, twice with the same seed.
    Result: every file of DESIGN.md section 5, identical metrics.json, the flight tracked
    (poses on every frame at altitude, VO within 5 cm of truth), a recording that reads back.
    """
    scn = _short_scenario(tmp_path)
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        assert experiment.main([str(scn), "--out", str(out), "--estimator", "iqr+fir", "--seed", "3"]) == 0
    a, b = ((o / "metrics.json").read_text() for o in outs)
    assert a == b
    m = json.loads(a)
    assert (m["scenario"], m["estimator"], m["vehicle"], m["trajectory"], m["seed"]) == (
        "short", "iqr+fir", "qr01", "hover", 3,
    )  # fmt: skip
    for f in ("metrics.json", "report.md", "recording.mcap", "plots/position.png", "plots/path3d.png"):
        assert (outs[0] / f).stat().st_size > 0, f
    assert m["availability"] >= 0.95 and m["frames"] >= 50
    assert m["vo"]["rmse_m"] < 0.05 and m["ekf"]["rmse_m"] < 0.1
    assert [w["axis"] for w in m["thesis"]["windows"]] == ["X", "Y"]  # the 1.5 s hover is under 2 s
    assert m["thesis"]["sigma_e_cm"] < 15
    keys_seen = {r.key for r in iter_recording(outs[0] / "recording.mcap")}
    assert {
        keys.setpoint(),
        keys.detections(),
        keys.vo(name="main"),
        keys.ekf_odometry(),
        keys.truth(),
    } <= keys_seen
