"""tagvio experiment end to end in lockstep on a short flight; scenario parsing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from apps import experiment
from apps.experiment.scenario import load_scenario
from services.recorder.mcapio import iter_recording
from tagvio import keys
from tagvio.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
SHORT = {"test": 2, "MotionStart": 3.0, "Tmotion": 1.0, "Trest": 1.5, "StartingPoint": [2.45, 1.725, -0.8]}


def _short_scenario(tmp_path: Path) -> Path:
    doc = yaml.safe_load((REPO / "configs" / "scenarios" / "qr01-hover.yaml").read_text())
    doc["trajectory"] = SHORT
    doc["name"] = "short"
    p = tmp_path / "short.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.parametrize(
    "name", ["qr01-square", "qr01-step", "hr01-square", "hr01-step", "qr01-hover", "qr01-hover-faults"]
)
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


def test_extra_tags_default_to_the_maps_tag_and_need_a_lockstep_run(tmp_path: Path) -> None:
    """extra_tags: a second print of 149 takes its size and rotation from the map; an id not
    in the map needs its size; a bad entry is named; a live run refuses them."""
    from tagvio.tagmap import load_map

    doc = yaml.safe_load((REPO / "configs" / "scenarios" / "qr01-hover.yaml").read_text())
    p = tmp_path / "x.yaml"
    p.write_text(yaml.safe_dump({**doc, "extra_tags": [{"id": 149, "position": [1.0, 2.0, -0.001]}]}))
    scn = load_scenario(p)
    tag_map = load_map(scn.map_path)
    (t,) = scn.world_tags(tag_map)
    real = tag_map.tags[149]
    assert t.id == 149 and t.size == real.size and t.position.tolist() == [1.0, 2.0, -0.001]
    assert abs(t.T_WA[:3, :3] - real.T_WA[:3, :3]).max() < 1e-9
    p.write_text(yaml.safe_dump({**doc, "extra_tags": [{"id": 99999, "position": [1.0, 2.0, 0.0]}]}))
    with pytest.raises(ConfigError, match=r"extra_tags\[0\]: id 99999 is not in the map: give its size"):
        load_scenario(p).world_tags(tag_map)
    p.write_text(yaml.safe_dump({**doc, "extra_tags": [{"position": [1.0, 2.0, 0.0]}]}))
    with pytest.raises(ConfigError, match="extra_tags must be a list"):
        load_scenario(p)
    p.write_text(yaml.safe_dump({**doc, "extra_tags": [{"id": 149, "position": [1.0, 2.0, 0.0]}]}))
    with pytest.raises(ConfigError, match="extra_tags are for lockstep runs"):
        experiment.run_one(load_scenario(p), tmp_path / "out", live=True)


def test_faults_are_checked_and_need_a_live_run(tmp_path: Path) -> None:
    """A bad fault entry names the entry; a lockstep run of a scenario with faults is refused."""
    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-hover-faults.yaml")
    assert [(f.at_s, f.kill, f.restart_after_s) for f in scn.faults] == [
        (7.5, "detector", 0.5),
        (11.0, "px4bridge", 0.5),
    ]
    doc = yaml.safe_load((REPO / "configs" / "scenarios" / "qr01-hover-faults.yaml").read_text())
    p = tmp_path / "f.yaml"
    for faults, match in [
        ([{"at_s": 1.0, "kill": "recorder"}], r"faults\[0\].kill: 'recorder' is not one of"),
        ([{"at_s": -1.0, "kill": "detector"}], r"faults\[0\].at_s"),
        ([{"at_s": 1.0, "kill": "camera", "restart_after_s": "soon"}], r"faults\[0\].restart_after_s"),
        ([{"kill": "camera"}], r"faults\[0\]: expected"),
        ({"at_s": 1.0}, "faults must be a list"),
    ]:
        p.write_text(yaml.safe_dump({**doc, "faults": faults}))
        with pytest.raises(ConfigError, match=match):
            load_scenario(p)
    p.write_text(
        yaml.safe_dump({**doc, "faults": [{"at_s": 1.0, "kill": "camera", "restart_after_s": None}]})
    )
    assert load_scenario(p).faults[0].restart_after_s is None
    with pytest.raises(ConfigError, match="--live"):
        experiment.run_one(load_scenario(p), tmp_path / "out")


def test_zenoh_transport_needs_px4_sitl(tmp_path: Path) -> None:
    """transport zenoh is PX4's own Zenoh module: our sim and px4-hil refuse it, naming why."""
    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-hover.yaml")
    scn = scn.with_(px4bridge={**scn.px4bridge, "transport": "zenoh"})
    for autopilot in ("sim", "px4-hil"):
        with pytest.raises(ConfigError, match="transport 'zenoh' needs --autopilot px4-sitl"):
            experiment.run_one(scn, tmp_path / autopilot, autopilot=autopilot)


@pytest.fixture(scope="module")
def short_flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 8 s take-off / step / land flown in lockstep (seed 3): (scenario file, output dir)."""
    tmp = tmp_path_factory.mktemp("short")
    scn = _short_scenario(tmp)
    out = tmp / "a"
    assert experiment.main([str(scn), "--out", str(out), "--estimator", "iqr+fir", "--seed", "3"]) == 0
    return scn, out


@pytest.mark.slow
def test_lockstep_flight_is_complete_and_deterministic(
    short_flight: tuple[Path, Path], tmp_path: Path
) -> None:
    """1. fly the short flight in lockstep a second time with the same seed.
    Result: every file of DESIGN.md section 5, identical metrics.json, the flight tracked
    (poses on every frame at altitude, VO within 5 cm of truth), a recording that reads back.
    """
    scn, first = short_flight
    again = tmp_path / "b"
    assert experiment.main([str(scn), "--out", str(again), "--estimator", "iqr+fir", "--seed", "3"]) == 0
    a, b = ((o / "metrics.json").read_text() for o in (first, again))
    assert a == b
    m = json.loads(a)
    assert (m["scenario"], m["estimator"], m["vehicle"], m["trajectory"], m["seed"]) == (
        "short", "iqr+fir", "qr01", "hover", 3,
    )  # fmt: skip
    for f in ("metrics.json", "report.md", "recording.mcap", "plots/position.png", "plots/path3d.png"):
        assert (first / f).stat().st_size > 0, f
    assert m["availability"] >= 0.95 and m["frames"] >= 50
    assert m["vo"]["rmse_m"] < 0.05 and m["ekf"]["rmse_m"] < 0.1
    assert [w["axis"] for w in m["thesis"]["windows"]] == ["X", "Y"]  # the 1.5 s hover is under 2 s
    assert m["thesis"]["sigma_e_cm"] < 15
    keys_seen = {r.key for r in iter_recording(first / "recording.mcap")}
    assert {
        keys.setpoint(),
        keys.detections(),
        keys.vo(name="main"),
        keys.ekf_odometry(),
        keys.truth(),
    } <= keys_seen


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["iqr+fir", "multitag"])
def test_lockstep_flight_through_the_wire_gives_the_same_metrics(
    short_flight: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, estimator: str
) -> None:
    """1. fly the short flight with every message between cores (Detections, VisionPose,
    setpoints, the EKF's odometry) handed over as the wire's decoded copy, as between
    separate processes; 2. the same handing over the dicts themselves, as a composed group.
    Result: metrics.json byte for byte the same either way (iqr+fir: against the fixture's)."""
    from apps.experiment import lockstep
    from tagvio import wire

    scn, first = short_flight
    direct = first
    if estimator != "iqr+fir":
        direct = tmp_path / "direct"
        assert experiment.main([str(scn), "--out", str(direct), "--estimator", estimator, "--seed", "3"]) == 0
    handed: list[str] = []

    def through_the_wire(_flight: object, msg: dict) -> dict:
        handed.append(msg["schema"])
        return wire.decode(wire.encode(msg), msg["schema"])

    monkeypatch.setattr(lockstep._Flight, "hand_over", through_the_wire)
    separate = tmp_path / "separate"
    assert experiment.main([str(scn), "--out", str(separate), "--estimator", estimator, "--seed", "3"]) == 0
    assert {"tagvio.Detections/1", "tagvio.VisionPose/1", "tagvio.Setpoint/1", "tagvio.Odometry/1"} <= set(
        handed
    )
    a, b = ((o / "metrics.json").read_text() for o in (direct, separate))
    assert json.loads(a)["estimator"] == estimator
    assert a == b


@pytest.mark.slow
def test_replay_into_another_estimator(short_flight: tuple[Path, Path], tmp_path: Path) -> None:
    """1. replay the lockstep recording without its vo/** (tagvio replay, real time) into a
    multitag estimator process through a private router, recording everything again.
    Result: the new poses come from multitag on the identical detections, cover almost every
    frame and agree with truth as well as the lockstep estimator's did (within 2 cm RMSE).
    """
    scn, first = short_flight
    out = tmp_path / "replay"
    rec = first / "recording.mcap"
    argv = [str(scn), "--replay", str(rec), "--estimator", "multitag", "--out", str(out)]
    assert experiment.main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())
    base = json.loads((first / "metrics.json").read_text())
    assert m["frames"] == base["frames"]
    assert m["availability"] >= 0.8
    assert abs(m["vo"]["rmse_m"] - base["vo"]["rmse_m"]) < 0.02
    from apps.analysis import load_recording

    vo = load_recording(out / "recording.mcap")[keys.vo(name="main")]
    assert {msg["estimator"] for _, msg in vo} == {"multitag"}
