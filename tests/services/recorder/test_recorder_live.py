"""The recorder and replay as processes over a real Zenoh router."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgpack
import pytest
from mcap.reader import NonSeekingReader

from services.recorder.mcapio import McapRecorder, iter_recording
from tagvio import keys, wire
from tagvio.bus import Bus
from tagvio.clock import SimClock

pytestmark = pytest.mark.slow


def _setpoint(seq: int) -> dict:
    return {
        **wire.header("tagvio.Setpoint/1", stamp_ns=time.time_ns(), seq=seq, source="test"),
        "p": [1.0, 2.0, -0.8],
        "v": [0.0, 0.0, 0.0],
        "a": [0.0, 0.0, 0.0],
        "yaw": 0.0,
        "yaw_rate": 0.0,
    }


def _vision_pose(seq: int) -> dict:
    return {
        **wire.header("tagvio.VisionPose/1", stamp_ns=time.time_ns(), seq=seq, source="est"),
        "estimator": "iqr",
        "valid": True,
        "p": [1.0, 2.0, -0.8],
        "q": [1.0, 0.0, 0.0, 0.0],
        "cov": [0.0] * 36,
        "quality": 50,
        "n_used": 3,
        "n_tags": 3,
        "reset_counter": 0,
        "compute_ms": 0.5,
        "candidates": [],
    }


def _wait_health(bus: Bus, service: str, timeout: float = 20.0) -> None:
    seen = threading.Event()
    bus.subscribe(keys.health("uav0", service), lambda m, k: seen.set(), expect="tagvio.Health/1")
    assert seen.wait(timeout), f"no Health from {service}"


def test_kill_9_leaves_a_readable_file(procs, tmp_path: Path) -> None:
    """1. start the recorder (flush every 0.2 s). 2. publish 100 setpoints at 50 Hz. 3. kill -9 it.
    Result: the mcap library reads the file (no footer, no summary) up to its last chunk: a
    contiguous run of our setpoints, at least those published before the last flush.
    """
    out = tmp_path / "rec.mcap"
    p = procs.start("run", "recorder", "--out", str(out), "--set", "flush_s=0.2", "--set", "chunk_size=4096")
    with Bus("test") as bus:
        _wait_health(bus, "recorder")
        pub = bus.publisher(keys.setpoint())
        for i in range(1, 101):
            pub.put(_setpoint(i))
            time.sleep(0.02)
        time.sleep(0.8)  # > flush_s: everything published is in a flushed chunk
        p.kill()
        p.wait(timeout=5)
    recs = [r for r in iter_recording(out) if r.key == keys.setpoint()]
    seqs = [msgpack.unpackb(r.data)["seq"] for r in recs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[-1] == 100
    assert seqs[0] <= 5
    # the library's own linear reader agrees, chunk by chunk, until the file ends
    with open(out, "rb") as f:
        n = 0
        try:
            for _, ch, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += ch.topic == keys.setpoint()
        except Exception:  # the torn end is expected to raise in the library
            pass
    assert n == len(seqs)


def test_replay_without_one_service(procs, tmp_path: Path) -> None:
    """1. write a recording of setpoints and vo poses. 2. replay it with --exclude 'tagvio/*/vo/**'.
    Result: every setpoint arrives, in order, and no vo pose does.
    """
    clock = SimClock()
    f = tmp_path / "in.mcap"
    with McapRecorder(f, clock=clock) as rec:
        for i in range(1, 61):
            rec.write(keys.setpoint(), wire.encode(_setpoint(i)))
            rec.write(keys.vo(name="main"), wire.encode(_vision_pose(i)))
            clock.advance(0.01)
    got: list[tuple[str, int]] = []
    lock = threading.Lock()
    with Bus("test") as bus:

        def on_msg(m: dict, k: str) -> None:
            with lock:
                got.append((k, m["seq"]))

        bus.subscribe("tagvio/**", on_msg)
        time.sleep(0.5)
        p = procs.start("replay", str(f), "--rate", "0", "--exclude", "tagvio/*/vo/**", "--start-delay", "2")
        assert p.wait(timeout=30) == 0, p.stderr.read().decode() if p.stderr else ""
        time.sleep(0.5)
    sp = [s for k, s in got if k == keys.setpoint()]
    assert sp == list(range(1, 61))
    assert not [k for k, _ in got if "/vo/" in k]
