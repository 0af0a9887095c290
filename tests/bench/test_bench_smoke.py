"""The benchmarks import, their tables format results, and the pipeline's measuring tools work.

No timing is asserted anywhere (speed belongs in bench/results.json): these tests check
that latencies are computed right from known stamps, and that the tiny PX4 the pipeline
bench plays gets ODOMETRY from a real px4bridge process whose time_usec maps back to the
capture stamp.
"""

from __future__ import annotations

import importlib
import math
import time
from pathlib import Path
from typing import Any

import pytest

from bench import bench_pipeline, bench_scale
from bench.__main__ import contract

BENCH = Path(__file__).resolve().parents[2] / "bench"
AREAS = sorted(p.stem for p in BENCH.glob("bench_*.py"))


@pytest.mark.parametrize("name", AREAS)
def test_every_bench_module_has_run_and_table(name: str) -> None:
    """Each bench/bench_<area>.py imports and exposes run(quick) and table(result)."""
    mod = importlib.import_module(f"bench.{name}")
    assert callable(mod.run) and callable(mod.table)


def _lat(p50: float) -> dict[str, float]:
    return {"p50": p50, "p99": 2 * p50, "max": 3 * p50, "n": 10}


def _pipeline_result() -> dict[str, Any]:
    run = {
        "label": "20 Hz",
        "estimator": "multitag",
        "rate_hz": 20.0,
        "tags_per_frame": 50.0,
        "e2e_ms": _lat(12.0),
        "detections_age_ms": _lat(9.0),
        "pose_age_ms": _lat(11.0),
        "dropped_frac": 0.0,
        "delivered_hz": 20.0,
        "throughput_ratio": 1.0,
        "bare_ms_p50": 8.0,
        "bare_cpu_ms_p50": 7.5,
        "cpu_ms_per_frame": {"camera": 1.0, "detector": 9.0, "estimator": 4.0, "px4bridge": 1.0},
        "detector_cpu_over_bare_cpu": 1.2,
        "loadavg": [3.0, 2.0, 1.0],
    }
    return {
        "runs": [run],
        "rate_hz": 20.0,
        "e2e_ms": {"p50": 12.0, "p99": 24.0, "max": 36.0},
        "composed_e2e_ms": {"p50": 10.0, "p99": 14.0, "max": 16.0},
        "dropped_frac": 0.0,
        "throughput_ratio": 1.0,
        "bare_ms_p50": 8.0,
        "idle_cpu_pct": {"detector": 2.0},
        "hot_path": {
            "detections_tags": 50,
            "detections_bytes": 20000,
            "vision_pose_bytes": 6000,
            "bare_detect": {"cpu_us": 7000.0, "wall_us": 7100.0},
            "core_detect": {"cpu_us": 8000.0, "wall_us": 8100.0},
        },
        "saturated_throughput_ratio": 0.9,
        "bare_paced_ms_p50": 10.0,
        "bare_pacing": {
            "back_to_back": 7.0,
            "paced_20hz": 10.5,
            "spin_40ms": 7.2,
            "paced_over_back_to_back": 1.5,
        },
    }


def test_estimator_bench_runs_every_method_with_an_odometry_prior() -> None:
    """Every method updates on the bench's frames with the bench's EKF messages (the motion prior)."""
    from bench import bench_estimator

    res = bench_estimator.run(quick=True, sizes=(5,), count=2)
    for m in bench_estimator.METHODS:
        assert math.isfinite(res[m]["5"]) and res[m]["5"] > 0, m
        assert math.isfinite(res[f"cpu:{m}"]["5"]), m


def test_pipeline_table_formats_a_result() -> None:
    """The pipeline table prints every run, the CPU table, the hot path and the goals line."""
    lines = bench_pipeline.table(_pipeline_result())
    text = "\n".join(lines)
    assert "| 20 Hz | separate | multitag | 20 |" in text
    assert "12.00" in text and "core/bare CPU 1.143" in text
    assert "1.5 x bare + 2 = 14.00 ms" in text and "1.15 x bare + 2 = 11.20 ms" in text
    assert "saturated pipeline throughput / bare detector throughput: 0.90" in text
    assert "at 20 Hz (10.00 ms; bare_pacing): separate p50 12.00 vs 1.5 x + 2 = 17.00 ms" in text
    assert "back to back 7.00, at 20 Hz 10.50 (1.50 x), after a 40 ms spin 7.20" in text


def test_scale_table_formats_a_result() -> None:
    """The scale table prints both maps and both views (a view with no frame says so)."""
    m = {
        "tags": 10000,
        "file_kb": 900.0,
        "load_s_p50": 3.0,
        "retained_mb": 4.0,
        "peak_mb": 100.0,
        "rss_delta_mb": 50.0,
    }
    lu = {"ids": 100, "get_us": 10.0, "corners_world_us": 800.0}
    us = {
        k: 100.0
        for k in (
            "assemble",
            "det_encode",
            "det_decode",
            "estimate:multitag",
            "estimate:iqr+fir",
            "vo_encode",
        )
    }
    res = {
        "map10k": m,
        "seed737": {**m, "tags": 737},
        "lookup10k": lu,
        "lookup737": lu,
        "build_s": 1.0,
        "save_s": 2.0,
        "view30": {"tags": 30, "frames": 4, "us_p50": us, "path_us_p50": 500.0},
        "view100": {"tags": 100, "frames": 0},
    }
    text = "\n".join(bench_scale.table(res))
    assert "| map10k | 10000 |" in text and "| seed737 | 737 |" in text
    assert "| 30 | 100 |" in text and "(no frame with that many tags)" in text


def test_scale_map_has_ten_thousand_unique_tags() -> None:
    """The generated scale map: 10,000 tags, ids 0..9999, on a 25 m floor, four sizes."""
    m = bench_scale.make_map()
    assert len(m) == 10_000 and m.ids() == list(range(10_000))
    ext = m.extent()
    assert ext[0, 0] == pytest.approx(0.125) and ext[1, 0] == pytest.approx(24.875)
    assert sorted({t.size for t in m}) == sorted(bench_scale.SIZES_M)


def test_analyse_latency_drops_and_matching() -> None:
    """analyse(): e2e from stamps, ODOMETRY matched by time_usec, drops counted by Frame seq.

    10 frames 50 ms apart in the window (seq 1..10), frame 4 never detected (dropped
    before the detector), frame 7 detected but its ODOMETRY lost; every other ODOMETRY
    arrives 20 ms after capture with a time_usec 30 us off (timesync error). One ODOMETRY
    of a frame outside the window and one duplicate must not count.
    """
    t0 = 1_700_000_000_000_000_000
    stamps = [t0 + k * 50_000_000 for k in range(10)]
    det = [(s, k + 1, s + 8_000_000, 40) for k, s in enumerate(stamps) if k != 3]
    vo = [(s, s + 12_000_000, True) for k, s in enumerate(stamps) if k != 3]
    ap = bench_pipeline.AP_OFFSET_NS
    odo = [(s + 20_000_000, (s + ap + 30_000) // 1000, 80) for k, s in enumerate(stamps) if k not in (3, 6)]
    odo.append(odo[0])  # a duplicate
    before = t0 - 50_000_000
    vo.append((before, before + 1, True))
    odo.append((before + 20_000_000, (before + ap) // 1000, 80))
    r = bench_pipeline.analyse(det, vo, odo, t0, t0 + 500_000_000)
    assert r["frames_published"] == 10 and r["detections"] == 9 and r["odometry"] == 8
    assert r["dropped_frac"] == pytest.approx(0.2)
    assert r["e2e_ms"]["p50"] == pytest.approx(20.0) and r["e2e_ms"]["max"] == pytest.approx(20.0)
    assert r["detections_age_ms"]["p50"] == pytest.approx(8.0)
    assert r["time_usec_err_us"]["max"] == pytest.approx(30.0)
    assert r["delivered_hz"] == pytest.approx(16.0)


def test_contract_lifts_the_service_ratio() -> None:
    """The driver's contract step: detector.ratio = service / bare, the core ratio kept."""
    res: dict[str, Any] = {
        "machine": {},
        "detector": {"bare_ms_p50": 2.0, "core_ms_p50": 2.2, "service_ms_p50": 3.0, "ratio": 1.1},
    }
    contract(res)
    assert res["detector"]["ratio"] == pytest.approx(1.5) and res["detector"]["core_ratio"] == 1.1
    assert len(res["machine"]["loadavg_end"]) == 3
    contract(res)  # idempotent
    assert res["detector"]["ratio"] == pytest.approx(1.5)


@pytest.mark.slow
def test_mini_px4_gets_odometry_from_a_real_bridge(procs: Any) -> None:
    """A px4bridge process binds to the bench's tiny PX4, converges timesync and sends ODOMETRY
    whose time_usec (autopilot clock, UNIX - 37 s) maps back to the VisionPose capture stamp."""
    from conftest import free_udp_port

    from tagvio import keys, wire
    from tagvio.bus import Bus

    port = free_udp_port()
    with bench_pipeline.MiniPX4(port) as px4, Bus("bench-test") as bus:
        healths: list[dict[str, Any]] = []
        bus.subscribe(
            keys.health("uav0", "px4bridge"), lambda m, _k: healths.append(m), expect="tagvio.Health/1"
        )
        proc = procs.start("run", "px4bridge", "--connection", f"udpin:127.0.0.1:{port}")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(
            h["counters"].get("timesync_converged") == 1 for h in healths
        ):
            assert proc.poll() is None
            time.sleep(0.1)
        assert any(h["counters"].get("timesync_converged") == 1 for h in healths)
        pub = bus.publisher(keys.vo("uav0", "main"))
        sent = []
        for i in range(1, 21):
            msg = wire.header("tagvio.VisionPose/1", stamp_ns=time.time_ns() - 5_000_000, seq=i, source="est")
            msg.update(
                estimator="multitag",
                valid=True,
                p=[1.0, 2.0, -1.0],
                q=[1.0, 0.0, 0.0, 0.0],
                cov=[0.0] * 36,
                quality=80,
                n_used=4,
                n_tags=4,
                reset_counter=0,
                compute_ms=1.0,
                candidates=[],
            )
            pub.put(msg)
            sent.append(msg["stamp_ns"])
            time.sleep(0.05)
        time.sleep(1.0)
        odo = px4.take()
    assert len(odo) >= 15
    stamps = sorted(sent)
    for arrival, time_usec, quality in odo:
        est = time_usec * 1000 - bench_pipeline.AP_OFFSET_NS
        nearest = min(stamps, key=lambda s: abs(s - est))
        assert abs(nearest - est) < 2_000_000, "time_usec does not map back to a capture stamp"
        assert arrival > nearest and quality == 80
    assert math.isfinite(odo[-1][0])


def test_round_trip_references_answer_and_leave_nothing(zenoh_router: str) -> None:
    """The round trip's two references: the bare detector in a child process finds the tags
    of a rendered view (its answer byte: tags found), the Zenoh echo answers a frame-sized
    payload from shared memory; closed, each child has ended and the shared image is gone."""
    from multiprocessing import shared_memory

    from bench.bare_process import BareProcess
    from bench.bench_detector import CAM720, _frames
    from bench.zenoh_echo import ZenohEcho
    from tagvio.bus import Bus
    from tagvio.camera_model import load_camera

    img = _frames(load_camera(CAM720), 1)[0]
    bp = BareProcess(img.shape[1], img.shape[0])
    try:
        assert bp.round_trip(img) > 0.0
        assert bp._ask()[0] > 20  # the second detect of the same image: ~50 tags in view
    finally:
        bp.close()
    assert bp._proc.returncode == 0
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=bp._shm.name)
    with Bus("bench-test") as bus:
        echo = ZenohEcho(bus, 27_250)
        try:
            assert math.isfinite(echo.round_trip(bytes(480 * 720)))
        finally:
            echo.close()
    assert echo._proc.returncode is not None
