"""The viz service on a live bus: 20 Hz frames + VisionPose + the rest, Health, RSS, the .rrd.

The viz runs as its own process (``tagvio run viz``, mode save) behind a real Zenoh router;
this test publishes a synthetic stack at 20 Hz from its own session for 12 s and reads the
viz's Health (rates in, logged, dropped_queue, queue_len, rss_mb gauges).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from services.viz.loadtest import run_load
from tagvio import keys
from tagvio.bus import Bus
from tagvio.wire import encode, header

REPO = Path(__file__).resolve().parents[3]
RERUN = Path(sys.executable).parent / "rerun"


def _wait_health(timeout: float) -> dict[str, Any] | None:
    got: list[dict[str, Any]] = []
    with Bus("viz-test-wait") as bus:
        bus.subscribe(keys.health(keys.DEFAULT_VEHICLE, "viz"), lambda m, _k: got.append(m))
        deadline = time.monotonic() + timeout
        while not got and time.monotonic() < deadline:
            time.sleep(0.1)
    return got[0] if got else None


@pytest.mark.slow
def test_viz_keeps_up_at_20hz_with_bounded_memory(procs: Any, tmp_path: Path) -> None:
    """Steps: 1. start the viz (save mode); 2. publish one Frame whose data does not match its size; 3. publish
    the 20 Hz stack for 12 s; 4. SIGTERM the viz; 5. verify the .rrd segments.

    Result: the viz logs what it receives (logged rate ~ the input rate), drops nothing from
    its queue, its queue stays short (no growing backlog), its RSS grows by less than 60 MB
    over the second half of the run, the bad frame is counted (bad_input) without a crash,
    it exits 0 and every .rrd segment verifies, each with the map and the candidates.
    """
    rrd = tmp_path / "live.rrd"
    viz = procs.start(
        "run",
        "viz",
        "--rrd",
        str(rrd),
        "--map",
        str(REPO / "configs/maps/seed-737.yaml"),
        "--set",
        "rrd_segment_s=6",
    )
    assert _wait_health(30.0) is not None, "viz published no Health"

    with Bus("viz-test-bad") as bus:
        pub = bus.publisher(keys.image(), heavy=True)
        bad = header("tagvio.Frame/1", stamp_ns=time.time_ns(), seq=1, source="bad")
        bad.update(camera="down", width=720, height=480, encoding="mono8", data=b"\x00" * 100)
        time.sleep(0.5)
        pub.put_bytes(encode(bad, check=False))  # fails validation on the viz's side
        time.sleep(0.5)

    res = run_load(12.0, rate_hz=20.0)
    healths = res["viz_health"]
    assert res["probe_poses"] >= 150
    assert len(healths) >= 10
    last = healths[-1]
    c = last["counters"]
    assert c.get("dropped_queue", 0) == 0
    assert c.get("bad_input", 0) >= 1
    assert last["state"] == "ok"
    # keeps up: on average the logging thread shows what comes in (images aside, read at 5 Hz;
    # a segment switch pauses it briefly, the queue absorbs that)
    window = healths[len(healths) // 3 : -3]
    arriving = [
        sum(v for k, v in h["rates_hz"].items() if k.startswith("in:") and k != "in:image") for h in window
    ]
    logged = [h["rates_hz"].get("logged", 0.0) for h in window]
    assert min(arriving) > 40  # the publisher runs (5 streams at ~20 Hz)
    assert sum(logged) >= 0.9 * sum(arriving), (logged, arriving)
    queue = [h["counters"].get("queue_len", 0) for h in healths]
    assert max(queue[len(queue) // 2 :]) < 100, queue
    rss = [h["counters"].get("rss_mb", 0) for h in healths]
    half = rss[len(rss) // 2 :]
    assert max(half) - min(half) < 60, rss

    viz.terminate()
    assert viz.wait(timeout=20) == 0, viz.stderr.read().decode()[-2000:]
    segments = sorted(tmp_path.glob("live*.rrd"))
    assert len(segments) >= 3, segments  # rrd_segment_s=6 over ~17 s
    subprocess.run([RERUN, "rrd", "verify", *segments], check=True, capture_output=True)
    with_poses = 0
    for seg in segments[1:]:  # later segments carry the static map again
        out = subprocess.run([RERUN, "rrd", "print", seg], capture_output=True, text=True, check=True).stdout
        assert "/world/map/tags" in out, seg
        with_poses += "/world/vo/main/candidates" in out
    assert with_poses >= 2  # 12 s of load over 6 s segments (some segments precede the load)
