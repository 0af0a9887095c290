"""A composed stack behaves exactly like the separate one: same keys, same messages.

The onboard path (camera -> detector -> estimator -> px4bridge -> ODOMETRY over UDP) runs
three times on the same 24 rendered frames (views ~9 cm apart, as in the bench): as four processes, then as one
``tagvio run group`` process with ``--delivery direct`` and with ``--delivery zenoh``. A Bus
in this process (outside every group) records every key and message; the tiny PX4 of the
pipeline bench records the ODOMETRY datagrams.
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO, free_port

from bench.bench_pipeline import MiniPX4, prepare_frames
from tagvio import keys
from tagvio.bus import Bus

MAP = str(REPO / "configs" / "maps" / "seed-737.yaml")
CAM = str(REPO / "configs" / "cameras" / "qr01-picam.yaml")  # the frames' (and qr01's) calibration
N_FRAMES = 24
VOLATILE = {"stamp_ns", "seq", "detector_ms", "compute_ms", "frame_seq"}
pytestmark = pytest.mark.slow


class Recorder:
    """Every message of ``tagvio/**`` by key (Health only noted by key)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_key: dict[str, list[dict[str, Any]]] = {}

    def __call__(self, msg: dict[str, Any], key: str) -> None:
        with self.lock:
            self.by_key.setdefault(key, []).append(msg)

    def messages(self, key: str) -> list[dict[str, Any]]:
        with self.lock:
            return list(self.by_key.get(key, []))


def _members(frames: Path, udp_port: int) -> list[list[str]]:
    return [
        # the calibration from its file, not from the first CameraInfo: four processes start in
        # their own time, and a detector without it yet sends corners without poses
        ["detector", "--map", MAP, "--set", f"camera_file={CAM}"],
        ["estimator", "--map", MAP, "--set", f"camera={CAM}"],
        ["px4bridge", "--connection", f"udpin:127.0.0.1:{udp_port}"],
        ["camera", "--source", "images", "--path", str(frames), "--set", "rate_hz=8", "--set", "on_end=hold"],
    ]


def _strip(msg: dict[str, Any]) -> dict[str, Any]:
    """A message without what differs from run to run (stamps, timings, numbering)."""
    return {k: v for k, v in msg.items() if k not in VOLATILE}


def _by_frame(rec: Recorder) -> tuple[dict[int, dict[str, Any]], dict[int, dict[str, Any]]]:
    """({frame seq: Detections}, {frame seq: VisionPose}), VisionPose matched by its stamp."""
    dets = {m["frame_seq"]: m for m in rec.messages(keys.detections("uav0"))}
    frame_of = {m["stamp_ns"]: seq for seq, m in dets.items()}
    vos = {frame_of[m["stamp_ns"]]: m for m in rec.messages(keys.vo("uav0", "main"))}
    return {k: _strip(m) for k, m in dets.items()}, {k: _strip(m) for k, m in vos.items()}


def _run(procs: Any, mode: str, frames: Path) -> tuple[Recorder, int, list[int]]:
    """One run of the onboard path; (what was seen outside, ODOMETRY count, exit codes)."""
    rec = Recorder()
    udp = free_port()
    with MiniPX4(udp) as px4, Bus("test-outside") as bus:
        bus.subscribe("tagvio/**", rec)
        time.sleep(0.3)
        members = _members(frames, udp)
        if mode == "separate":
            ps = [procs.start("run", *m) for m in members[:3]]
            time.sleep(3.0)  # every subscriber up before the first frame
            ps.append(procs.start("run", *members[3]))
        else:
            argv = ["run", "group", "--delivery", mode]
            for m in members:
                argv += ["--", *m]
            ps = [procs.start(*argv)]
        deadline = time.monotonic() + 60.0
        camera = keys.health("uav0", "camera")
        while time.monotonic() < deadline and not any(
            "end of input" in m.get("message", "") for m in rec.messages(camera)
        ):
            time.sleep(0.2)
        time.sleep(1.5)  # the last frame through the path
        for p in ps:
            p.send_signal(signal.SIGINT)
        codes = []
        for p in ps:
            try:
                codes.append(p.wait(timeout=15))
            except subprocess.TimeoutExpired:
                p.kill()
                codes.append(-9)
        odometry = len(px4.take())
    return rec, odometry, codes


def test_composed_stack_gives_the_same_keys_and_messages(procs: Any, tmp_path: Path) -> None:
    """1. Render 24 frames along the bench's closed loop; the camera plays them at 8 Hz and holds.
    2. Run the onboard path as four processes, then as one group (direct), then (zenoh).
    Result: the same set of keys seen from outside (frames, info, detections, vo/main and a
    Health per service), each frame's Detections and VisionPose equal field for field
    (stamps, timings and numbering aside), for the frames both runs detected (a run's first
    frames may go out before a route exists, and a busy machine makes the latest-only
    detector skip some: at least half in common), ODOMETRY for the poses after the bridge's link
    came up, every exit code 0.
    """
    frames = tmp_path / "frames"
    prepare_frames(frames, N_FRAMES)
    runs = {mode: _run(procs, mode, frames) for mode in ("separate", "direct", "zenoh")}
    base_det, base_vo = _by_frame(runs["separate"][0])
    want = {
        keys.image("uav0", "down"),
        keys.camera_info("uav0", "down"),
        keys.detections("uav0"),
        keys.vo("uav0", "main"),
        *(keys.health("uav0", s) for s in ("camera", "detector", "estimator-main", "px4bridge")),
    }
    assert len(base_det) >= N_FRAMES // 2 and len(base_vo) >= N_FRAMES // 2
    assert sum(m["valid"] for m in base_vo.values()) >= N_FRAMES // 2, "the loop's views give poses"
    for mode, (rec, odometry, codes) in runs.items():
        assert codes == [0] * len(codes), (mode, codes)
        assert set(rec.by_key) == want, (mode, set(rec.by_key) ^ want)
        det, vo = _by_frame(rec)
        common = det.keys() & base_det.keys()  # a first frame may leave before a route exists
        assert len(common) >= N_FRAMES // 2, (mode, sorted(det), sorted(base_det))
        assert all(det[k] == base_det[k] for k in common), mode
        common = vo.keys() & base_vo.keys()
        assert len(common) >= N_FRAMES // 2, (mode, sorted(vo), sorted(base_vo))
        assert all(vo[k] == base_vo[k] for k in common), mode
        # the first poses may come before the bridge has heard the autopilot (1 Hz HEARTBEAT) or
        # synced its clock, and a loaded machine makes some stale: the bridge drops (and counts)
        # those; the rest go out as ODOMETRY in every mode
        valid = sum(m["valid"] for m in vo.values())
        assert valid // 2 <= odometry <= valid, (mode, odometry, valid)
        sources = {m["source"] for m in rec.messages(keys.health("uav0", "detector"))}
        assert sources == {"detector"}, "each member keeps its own Health"
