"""``tagvio demo``: the scenario becomes valid service configs; missing pieces are said, not faked."""

from __future__ import annotations

import dataclasses
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import REPO

from apps.demo import apply_overrides
from apps.experiment.scenario import load_scenario
from apps.experiment.stackset import scenario_sets
from apps.up import load_stack
from tagvio.camera_model import load_camera
from tagvio.config import load_config

SCENARIOS = sorted((REPO / "configs" / "scenarios").glob("*.yaml"))


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda p: p.stem)
def test_scenario_overrides_are_valid_service_configs(scenario: Path, tmp_path: Path) -> None:
    """Result: every override loads in its service's own Config (so no service refuses to start),
    the sim starts at the scenario's launch spot (or the trajectory's first point), and the
    camera_info written for the camera has the scenario's intrinsics."""
    sets, dropped = scenario_sets(load_scenario(scenario), tmp_path)
    assert dropped == []  # every scenario key reaches a service
    for svc, kv in sets.items():
        cfg_cls = importlib.import_module(f"services.{svc}.config").Config
        cfg = load_config(cfg_cls, None, overrides=yaml.safe_load(yaml.safe_dump(kv)))
        assert dataclasses.is_dataclass(cfg)
    doc = yaml.safe_load(scenario.read_text())
    start = sets["sim"]["start_position"]
    if doc.get("launch"):
        assert start[:2] == pytest.approx(doc["launch"]) and start[2] == 0.0
    cam = load_camera(sets["camera"]["camera_info"])
    c = doc["camera"]
    assert (cam.width, cam.height) == (c["width"], c["height"])
    assert [cam.fx, cam.fy, cam.cx, cam.cy] == pytest.approx(
        [c["fx"], c.get("fy", c["fx"]), c["cx"], c["cy"]]
    )
    stack = apply_overrides(load_stack(REPO / "configs" / "stack" / "sim.yaml", out=str(tmp_path)), sets)
    sim = next(s for s in stack.services if s.service == "sim")
    assert "--set" in sim.args and any(a.startswith("start_position=") for a in sim.args)


def test_demo_says_what_is_missing_instead_of_faking(tmp_path: Path) -> None:
    """Steps: ``tagvio demo --report-only`` on an empty folder.

    Result: exit 1, and it names the missing recording and .rrd; no report file appears.
    """
    r = subprocess.run(
        [sys.executable, "-m", "apps.cli", "demo", "--report-only", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert "incomplete demo" in r.stdout and "no recording at" in r.stdout and "no .rrd at" in r.stdout
    assert not (tmp_path / "report.md").exists()


def _truth(t_ns: int, z: float, armed: bool, lag_ns: int = 0) -> tuple[int, dict]:
    return t_ns + lag_ns, {"stamp_ns": t_ns, "p": [1.0, 1.0, z], "armed": armed}


def test_flight_check_tells_a_flight_from_a_vehicle_that_stayed_down() -> None:
    """Result: armed + 0.8 m up is a flight; never armed with a lagging sim names both facts."""
    from apps.demo import flight_check

    flew = {"tagvio/uav0/sim/truth": [_truth(i * 10**8, -0.8 * min(1, i / 20), True) for i in range(50)]}
    assert flight_check(flew) == []
    down = {"tagvio/uav0/sim/truth": [_truth(i * 10**8, 0.0, False, lag_ns=2 * 10**9) for i in range(50)]}
    (why,) = flight_check(down)
    assert "never armed" in why and "2.0 s behind real time" in why
    assert "no simulator truth" in flight_check({})[0]
