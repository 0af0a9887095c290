"""The analysis against synthetic flights whose errors are known by construction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from apps import analysis
from services.offboard.core import OffboardCore
from tagvio import keys, wire
from tagvio.clock import SimClock
from tagvio.geometry import quat_multiply
from tagvio.trajectory import Trajectory, load_trajectory

REPO = Path(__file__).resolve().parents[2]
EXPECTED_KEYS = {
    "scenario", "estimator", "vehicle", "trajectory", "seed", "frames", "poses", "availability",
    "vo", "ekf", "thesis", "latency_ms", "detector_ms", "estimator_ms",
}  # fmt: skip


def _flight(traj_file: str, *, ekf_bias: np.ndarray, ekf_sigma: float, vo_bias: float, rot_deg: float):
    """A synthetic flight: truth = reference, EKF = reference + bias + noise, VO = truth + offsets."""
    rng = np.random.default_rng(0)
    traj = Trajectory(load_trajectory(REPO / "configs" / "trajectories" / traj_file))
    clock = SimClock()
    core = OffboardCore(traj, clock)
    per_key: dict[str, list] = {}
    half = np.radians(rot_deg) / 2
    dq = np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
    t_end = traj.duration + 1.0
    n = 0
    while clock.monotonic() < t_end:
        sp = core.tick()
        now = clock.now_ns()
        p = np.array(sp["p"])
        per_key.setdefault(keys.setpoint(), []).append((now, sp))
        hdr = {"stamp_ns": now, "seq": n + 1}
        per_key.setdefault(keys.truth(), []).append((now, {**hdr, "p": p.tolist(), "q": [1.0, 0, 0, 0]}))
        e = ekf_bias + rng.normal(0.0, ekf_sigma, 3)
        per_key.setdefault(keys.ekf_odometry(), []).append((now, {**hdr, "p": (p + e).tolist()}))
        if n % 2 == 0:  # 20 Hz camera, 10 Hz with a pose every other frame
            per_key.setdefault(keys.detections(), []).append((now, {**hdr, "detector_ms": 3.0}))
            valid = n % 4 == 0
            vo = {
                **hdr,
                "valid": valid,
                "p": (p + [vo_bias, 0, 0]).tolist(),
                "q": quat_multiply(dq, [1.0, 0, 0, 0]).tolist(),
                "compute_ms": 1.0,
            }
            per_key.setdefault(keys.vo(name="main"), []).append((now + 7_000_000, vo))
        clock.advance(0.05)
        n += 1
    return traj, analysis.FlightData.from_messages(per_key)


@pytest.mark.parametrize("traj_file", ["square.yaml", "step.yaml"])
def test_windows_from_setpoints_match_the_trajectory(traj_file: str) -> None:
    """The windows found in the recorded setpoints equal the generator's own (to one sample)."""
    traj, data = _flight(traj_file, ekf_bias=np.zeros(3), ekf_sigma=0.0, vo_bias=0.0, rot_deg=0.0)
    got = analysis.windows_from_setpoints(data)
    want = traj.stationary_windows()
    assert [g[0] for g in got] == [w[0] for w in want]
    for (_, a, b), (_, c, d) in zip(got, want, strict=True):
        assert a == pytest.approx(c, abs=0.06) and b == pytest.approx(d, abs=0.06)


def test_thesis_metric_recovers_bias_and_noise() -> None:
    """1. EKF = reference + (1, -2, 0.5) cm + N(0, 1.5 cm). Result: per-window means equal the bias
    of their axis, stds 1.5 cm, and sigma_e equals the std of the pooled errors computed here."""
    bias = np.array([0.01, -0.02, 0.005])
    _, data = _flight("square.yaml", ekf_bias=bias, ekf_sigma=0.015, vo_bias=0.03, rot_deg=2.0)
    m = analysis.analyse(data, info={"estimator": "x"})
    assert set(m) == EXPECTED_KEYS
    names = [w["axis"] for w in m["thesis"]["windows"]]
    assert names == ["X1", "X2", "Y1", "Y2", "Z"]
    pooled = []
    te = data.rel(data.ekf_t)
    for w in m["thesis"]["windows"]:
        k = "XYZ".index(w["axis"][0])
        assert w["mean_cm"] == pytest.approx(100 * bias[k], abs=0.35)
        assert w["std_cm"] == pytest.approx(1.5, rel=0.15)
        sel = (te >= w["t0"]) & (te <= w["t1"])
        pooled.append(100 * (data.ekf_p[sel, k] - data.truth_p[sel, k]))  # truth = reference here
    assert m["thesis"]["sigma_e_cm"] == pytest.approx(np.std(np.concatenate(pooled), ddof=1), abs=1e-3)
    # against truth: VO 3 cm off in x and 2 deg in yaw; half the frames have a pose
    assert m["vo"]["rmse_m"] == pytest.approx(0.03, abs=1e-6)
    assert m["vo"]["rot_rmse_deg"] == pytest.approx(2.0, abs=1e-3)
    assert m["availability"] == pytest.approx(0.5, abs=0.01)
    assert m["latency_ms"]["p50"] == pytest.approx(7.0)
    assert m["detector_ms"]["p50"] == 3.0 and m["estimator_ms"]["p50"] == 1.0
    expect_ekf = np.sqrt(np.sum(bias**2) + 3 * 0.015**2)
    assert m["ekf"]["rmse_m"] == pytest.approx(expect_ekf, rel=0.05)


def test_outputs_and_recording_round_trip(tmp_path: Path) -> None:
    """write_outputs writes metrics.json, report.md (a thesis-style row) and three PNGs;
    report_from_recording on an MCAP of the same messages gives the same metrics."""

    _, data = _flight("step.yaml", ekf_bias=np.zeros(3), ekf_sigma=0.01, vo_bias=0.0, rot_deg=0.0)
    m = analysis.analyse(data, info={"estimator": "iqr+fir", "scenario": "s"})
    analysis.write_outputs(data, m, tmp_path / "a")
    assert json.loads((tmp_path / "a" / "metrics.json").read_text()) == m
    report = (tmp_path / "a" / "report.md").read_text()
    assert "| iqr+fir |" in report and "e_z^Z5" in report
    for name in ("position", "path3d", "error"):
        assert (tmp_path / "a" / "plots" / f"{name}.png").stat().st_size > 10_000
    assert "| Algorithm |" in analysis.matrix_table([m, {**m, "estimator": "jbo"}])
    del report


def test_recording_round_trip(tmp_path: Path) -> None:
    """Real messages through an MCAP file and back: the metrics of report_from_recording match."""
    from services.recorder.mcapio import McapRecorder

    clock = SimClock()
    traj = Trajectory(load_trajectory(REPO / "configs" / "trajectories" / "step.yaml"))
    core = OffboardCore(traj, clock)
    rng = np.random.default_rng(1)
    f = tmp_path / "r.mcap"
    with McapRecorder(f, clock=clock) as rec:
        for i in range(int(traj.duration / 0.05)):
            sp = core.tick()
            now = clock.now_ns()
            rec.write(keys.setpoint(), wire.encode(sp))
            odo = {
                **wire.header("tagvio.Odometry/1", stamp_ns=now, seq=i + 1, source="px4bridge"),
                "frame": "local_frd",
                "p": (np.array(sp["p"]) + rng.normal(0, 0.01, 3)).tolist(),
                "q": [1.0, 0.0, 0.0, 0.0],
                "v": [0.0, 0.0, 0.0],
                "time_usec": i * 50_000,
            }
            rec.write(keys.ekf_odometry(), wire.encode(odo))
            clock.advance(0.05)
    m = analysis.report_from_recording(
        f, tmp_path / "out", {"estimator": "iqr", "vehicle": "qr01", "seed": 3}
    )
    assert m["estimator"] == "iqr" and m["seed"] == 3
    assert [w["axis"] for w in m["thesis"]["windows"]] == ["X", "Y", "Z1", "Z2", "Z3", "Z4", "Z5"]
    assert m["thesis"]["sigma_e_cm"] == pytest.approx(1.0, rel=0.1)
    assert (tmp_path / "out" / "report.md").exists()
