"""The seed trajectory generator against independent constructions (finite differences, seed numbers)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.offboard.core import OffboardCore
from tagvio import wire
from tagvio.clock import SimClock
from tagvio.errors import ConfigError
from tagvio.tagmap import load_map
from tagvio.trajectory import Trajectory, TrajectoryParams, load_trajectory, quintic

REPO = Path(__file__).resolve().parents[3]
TRAJ = REPO / "configs" / "trajectories"


def test_seed_file_loads_as_it_is() -> None:
    """1. load the seed's working-branch file. Result: its values, square, 75 s (section 7.4)."""
    p = load_trajectory(TRAJ / "trajectoryParameters.yaml")
    assert p.test == 0 and p.StartingPoint == (-1.0, 1.0, -0.8)
    assert (p.MotionStart, p.Tmotion, p.Trest, p.deltaX, p.deltaY) == (15.0, 10.0, 2.0, 2.0, 2.0)
    traj = Trajectory(p)
    assert traj.duration == pytest.approx(75.0)
    # working branch: A -> -y -> +x -> +y -> A, then Land (A.x, A.y, 0)
    wp = traj.waypoints
    assert wp[1] == pytest.approx([-1, -1, -0.8]) and wp[3] == pytest.approx([1, -1, -0.8])
    assert wp[5] == pytest.approx([1, 1, -0.8]) and wp[-1] == pytest.approx([-1, 1, 0.0])


def test_bad_file_names_key(tmp_path: Path) -> None:
    f = tmp_path / "t.yaml"
    f.write_text("offboard_control:\n  ros__parameters:\n    Tmotion: fast\n")
    with pytest.raises(ConfigError, match="Tmotion"):
        load_trajectory(f)


def test_quintic_boundary_conditions() -> None:
    """h(0)=0, h(1)=1, h'=h''=0 at both ends, peak speed 1.875 (section 7.5)."""
    assert quintic(0.0) == (0.0, 0.0, 0.0)
    h, dh, ddh = quintic(1.0)
    assert (h, dh, ddh) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    assert quintic(0.5)[1] == pytest.approx(1.875)


@pytest.mark.parametrize("test", [0, 1, 2, 3])
def test_derivatives_match_finite_differences(test: int) -> None:
    """v and a of every sample equal central differences of p (an independent construction)."""
    traj = Trajectory(TrajectoryParams(test=test, MotionStart=2.0, Tmotion=3.0, Trest=1.0, deltaZ=0.3))
    h = 1e-4
    for t in np.arange(0.0, traj.duration, 0.173):
        s = traj.sample(t)
        pm, pp = traj.sample(t - h).p, traj.sample(t + h).p
        if traj.sample(t - h).segment != traj.sample(t + h).segment:
            continue
        assert s.v == pytest.approx((pp - pm) / (2 * h), abs=1e-5)
        vm, vp = traj.sample(t - h).v, traj.sample(t + h).v
        assert s.a == pytest.approx((vp - vm) / (2 * h), abs=1e-3)


def test_continuity_and_phases() -> None:
    """Position is continuous over segment boundaries; phases run takeoff, motion/rest, land, done."""
    traj = Trajectory(load_trajectory(TRAJ / "square.yaml"))
    ts = np.arange(0.0, traj.duration + 2.0, 0.01)
    ps = np.array([traj.sample(t).p for t in ts])
    assert np.max(np.linalg.norm(np.diff(ps, axis=0), axis=1)) < 0.01
    phases = [traj.sample(t).phase for t in ts]
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order[0] == "takeoff" and order[-2:] == ["land", "done"]
    assert set(order[1:-2]) == {"motion", "rest"}
    assert traj.sample(traj.duration + 1).p == pytest.approx([3.45, 2.725, 0.0])


def test_step_windows_are_the_thesis_windows() -> None:
    """The thesis' step windows Z1..Z5 = [5,10], [14,19], ... [41,46] s (its origin = MotionStart - 1 s)."""
    traj = Trajectory(load_trajectory(TRAJ / "step.yaml"))
    assert traj.duration == pytest.approx(78.0)
    w = {name: (a - 14.0, b - 14.0) for name, a, b in traj.stationary_windows()}
    assert [n for n in w] == ["X", "Y", "Z1", "Z2", "Z3", "Z4", "Z5"]
    for i, t0 in enumerate([5, 14, 23, 32, 41]):
        assert w[f"Z{i + 1}"] == pytest.approx((t0, t0 + 5))
    # the altitudes: 1.1, 1.4, 1.7, 1.4, 1.1 m in the five windows
    zs = [-traj.sample(0.5 * (a + b) + 14.0).p[2] for n, (a, b) in w.items() if n.startswith("Z")]
    assert zs == pytest.approx([1.1, 1.4, 1.7, 1.4, 1.1])


def test_square_windows_reference_is_constant() -> None:
    """In each square window the reference of its axis does not move (and the others do, somewhere)."""
    traj = Trajectory(load_trajectory(TRAJ / "square.yaml"))
    wins = traj.stationary_windows()
    assert [w[0] for w in wins] == ["X1", "X2", "Y1", "Y2", "Z"]
    for name, a, b in wins:
        k = "XYZ".index(name[0])
        vals = [traj.sample(t).p[k] for t in np.linspace(a, b - 1e-6, 200)]
        assert max(vals) - min(vals) < 1e-12, name
        assert b - a >= 11.0


@pytest.mark.parametrize("name", ["square.yaml", "step.yaml", "survey.yaml"])
def test_trajectories_fit_the_seed_map(name: str) -> None:
    """Every waypoint and the camera footprint (720x480, f=600) stay on the 737-tag mat."""
    tm = load_map(REPO / "configs" / "maps" / "seed-737.yaml")
    pos = np.array([tm.get(i).position for i in tm.ids()])
    lo, hi = pos.min(axis=0)[:2] - 0.07, pos.max(axis=0)[:2] + 0.07
    traj = Trajectory(load_trajectory(TRAJ / name))
    for wp in traj.waypoints:
        alt = -wp[2]
        half = np.array([360, 240]) / 600 * max(alt, 0.0) + 0.105
        assert np.all(wp[:2] - half >= lo) and np.all(wp[:2] + half <= hi), (wp, lo, hi)


def test_survey_mows_the_rectangle_and_returns() -> None:
    """The survey: lines along x, alternating, evenly apart, that cover its rectangle; back to A, land.

    Checked against the definition (not the generator's loop): line i lies at y = A.y - i gap
    and runs -x for even i, +x for odd; every point of the rectangle is within gap / 2 of
    the flown path; the vehicle rests at each corner of the path.
    """
    p = load_trajectory(TRAJ / "survey.yaml")
    assert p.test == 3 and p.name == "survey"
    traj = Trajectory(p)
    A = np.array(p.StartingPoint)
    n, gap = p.survey_lines, p.deltaY / (p.survey_lines - 1)
    rests = traj.waypoints[1::2]  # each motion's end point, where the vehicle rests
    corners = []
    for i in range(n):
        x0, x1 = (A[0], A[0] - p.deltaX) if i % 2 == 0 else (A[0] - p.deltaX, A[0])
        corners += ([] if i == 0 else [(x0, A[1] - i * gap)]) + [(x1, A[1] - i * gap)]
    assert rests[:-2, :2] == pytest.approx(np.array(corners))
    assert rests[-2] == pytest.approx(A) and rests[-1] == pytest.approx([A[0], A[1], 0.0])
    assert np.all(traj.waypoints[:-2, 2] == A[2])
    assert traj.duration == pytest.approx(p.MotionStart + (2 * n + 1) * (p.Tmotion + p.Trest))
    path = np.array([traj.sample(t).p[:2] for t in np.arange(p.MotionStart, traj.analysis_end, 0.05)])
    gx, gy = np.meshgrid(np.linspace(A[0] - p.deltaX, A[0], 34), np.linspace(A[1] - p.deltaY, A[1], 21))
    grid = np.c_[gx.ravel(), gy.ravel()]
    nearest = np.min(np.linalg.norm(grid[:, None, :] - path[None, :, :], axis=2), axis=1)
    assert nearest.max() <= gap / 2 + 1e-3
    with pytest.raises(ValueError, match="survey_lines"):
        TrajectoryParams(test=3, survey_lines=1)


def test_core_messages_validate_and_arm() -> None:
    """OffboardCore on a SimClock: valid Setpoint/1, arm after 1 s, phase done and arm false at the end."""
    clock = SimClock()
    traj = Trajectory(TrajectoryParams(test=2, MotionStart=2.0, Tmotion=1.0, Trest=1.0))
    core = OffboardCore(traj, clock, arm=True)
    msgs = []
    for _ in range(int((traj.duration + 1.0) / 0.05)):
        msgs.append(wire.decode(wire.encode(core.tick()), expect="tagvio.Setpoint/1"))
        clock.advance(0.05)
    assert not msgs[0]["arm"] and msgs[30]["arm"]
    assert msgs[-1]["phase"] == "done" and not msgs[-1]["arm"] and core.done
    assert [m["seq"] for m in msgs] == list(range(1, len(msgs) + 1))
    assert msgs[0]["stamp_ns"] < msgs[1]["stamp_ns"]
    assert math.isclose(msgs[0]["p"][2], -1.0)
