"""The offboard service as a process through a real Zenoh router."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from tagvio import keys
from tagvio.bus import Bus

pytestmark = pytest.mark.slow


def test_service_publishes_the_trajectory_and_exits(procs, tmp_path: Path) -> None:
    """1. run offboard on a 3.5 s hover trajectory with arm on and exit_when_done.
    Result: it exits 0 by itself; Setpoints arrive at >= 10 Hz on keys.setpoint, seq without
    gaps, phases takeoff -> motion -> rest -> land -> done, arm true only before done, the
    motion's velocity feed-forward non-zero, the last setpoint on the floor.
    """
    traj = tmp_path / "t.yaml"
    traj.write_text(
        "offboard_control:\n  ros__parameters:\n    test: 2\n    MotionStart: 1.0\n    Tmotion: 0.5\n"
        "    Trest: 0.5\n    StartingPoint: [1.0, 2.0, -0.8]\n    deltaZ: 0.3\n"
    )
    got: list[dict] = []
    lock = threading.Lock()
    with Bus("test") as bus:

        def on_sp(m: dict, k: str) -> None:
            with lock:
                got.append(m)

        bus.subscribe(keys.setpoint(), on_sp, expect="tagvio.Setpoint/1")
        p = procs.start(
            "run", "offboard", "--trajectory", str(traj), "--set", "arm=true", "--set", "exit_when_done=true",
            "--set", "done_hold_s=1.0", "--set", "start_delay_s=1.5",
        )  # fmt: skip
        assert p.wait(timeout=40) == 0
    with lock:
        msgs = list(got)
    assert len(msgs) >= 40
    seqs = [m["seq"] for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    span_s = (msgs[-1]["stamp_ns"] - msgs[0]["stamp_ns"]) / 1e9
    assert len(msgs) / span_s >= 10.0
    phases = [m["phase"] for m in msgs]
    order = [ph for i, ph in enumerate(phases) if i == 0 or ph != phases[i - 1]]
    assert order[-3:] == ["rest", "land", "done"] and "motion" in order
    assert all(m["arm"] for m in msgs if m["phase"] in ("motion", "rest", "land"))
    assert not any(m["arm"] for m in msgs if m["phase"] == "done")
    assert max(abs(m["v"][2]) for m in msgs if m["phase"] == "motion") > 0.3
    assert msgs[-1]["p"] == [1.0, 2.0, 0.0]
