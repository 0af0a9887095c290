"""Load test of the viz service on a live bus: a 20 Hz synthetic stack, a pose-path probe, Health.

``python -m services.viz.loadtest --duration 300 [--start-viz] [--out DIR]`` (needs a router:
``tagvio run router`` or TAGVIO_ZENOH_CONNECT) publishes, at ``--rate`` Hz, a Frame (mono8
720x480), Detections, VisionPose, Odometry, Setpoint and Truth per tick, like a running stack,
with stamps = publish time. A probe subscriber measures the VisionPose latency (receive time -
stamp) as another consumer of the pose path sees it; the viz service's Health messages are
collected (rates in, logged, dropped, queue_len, rss_mb). With ``--start-viz`` the viz service
is started as a separate process (``mode=save`` into DIR); run once with and once without it
to compare the probe's latency. Prints a JSON summary.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.viz.synthetic import synthetic_flight
from tagvio import keys
from tagvio.bus import Bus
from tagvio.camera_model import CameraModel
from tagvio.tagmap import TagMap, load_map
from tagvio.vehicle import load_vehicle

REPO = Path(__file__).resolve().parent.parent.parent


def frame_groups(
    tag_map: TagMap, n: int = 40, rate_hz: float = 20.0, vehicle: str = keys.DEFAULT_VEHICLE
) -> list[list[tuple[str, dict[str, Any]]]]:
    """``n`` ticks of synthetic messages, each tick = the messages of one camera frame (+ 1 truth)."""
    cam = CameraModel.simple(720, 480, 600.0, name=keys.DEFAULT_CAMERA)
    veh = load_vehicle("qr01")
    groups: list[list[tuple[str, dict[str, Any]]]] = []
    truth: dict[str, Any] | None = None
    for key, msg, _ in synthetic_flight(
        tag_map, cam, veh.T_BC, duration_s=n / rate_hz, rate_hz=rate_hz, vehicle=vehicle
    ):
        schema = msg["schema"]
        if schema == "tagvio.CameraInfo/1":
            continue
        if schema == "tagvio.Truth/1":
            truth = msg
            continue
        if schema == "tagvio.Frame/1":
            groups.append([])
            if truth is not None:
                groups[-1].append((keys.truth(vehicle), truth))
        groups[-1].append((key, msg))
    return groups


def publish_loop(
    bus: Bus, groups: list[list[tuple[str, dict[str, Any]]]], rate_hz: float, stop: threading.Event
) -> int:
    """Publish the groups cyclically at ``rate_hz`` with fresh stamps until ``stop``; returns ticks."""
    pubs: dict[str, Any] = {}
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    k = 0
    while not stop.is_set():
        group = groups[k % len(groups)]
        now = time.time_ns()
        for key, msg in group:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = bus.publisher(key, heavy=msg["schema"] == "tagvio.Frame/1")
            m = copy.copy(msg)
            m["stamp_ns"] = now
            m["seq"] = k + 1
            if m["schema"] == "tagvio.Odometry/1":
                m["time_usec"] = int(k * period * 1e6)
            pub.put(m)
        k += 1
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        else:
            t_next = time.monotonic()
    return k


def run_load(
    duration_s: float,
    *,
    rate_hz: float = 20.0,
    vehicle: str = keys.DEFAULT_VEHICLE,
    tag_map: TagMap | None = None,
    on_health: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Publish for ``duration_s``; return the probe latency and the viz Health snapshots."""
    tag_map = tag_map or load_map(REPO / "configs" / "maps" / "seed-737.yaml")
    groups = frame_groups(tag_map, rate_hz=rate_hz, vehicle=vehicle)
    lat_ms: list[float] = []
    healths: list[dict[str, Any]] = []
    stop = threading.Event()
    with Bus("viz-loadtest", vehicle=vehicle) as bus:

        def probe(msg: dict[str, Any], _key: str) -> None:
            lat_ms.append((time.time_ns() - msg["stamp_ns"]) / 1e6)

        def health(msg: dict[str, Any], _key: str) -> None:
            healths.append(msg)
            if on_health is not None:
                on_health(msg)

        bus.subscribe(keys.vo(vehicle, "main"), probe, expect="tagvio.VisionPose/1")
        bus.subscribe(keys.health(vehicle, "viz"), health, expect="tagvio.Health/1")
        t = threading.Thread(target=lambda: stop.wait(duration_s) or stop.set(), daemon=True)
        t.start()
        ticks = publish_loop(bus, groups, rate_hz, stop)
        time.sleep(1.5)  # the last Health of the viz
    a = np.asarray(lat_ms) if lat_ms else np.zeros(1)
    return {
        "duration_s": duration_s,
        "rate_hz": rate_hz,
        "ticks": ticks,
        "probe_poses": len(lat_ms),
        "probe_latency_ms": {
            "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)),
            "max": float(a.max()),
        },
        "viz_health": healths,
    }


def summarize_health(healths: list[dict[str, Any]]) -> dict[str, Any]:
    """Queue depth, RSS over time and the last counters/rates of the viz service."""
    if not healths:
        return {}
    last = healths[-1]
    return {
        "n_health": len(healths),
        "queue_len": [h["counters"].get("queue_len", 0) for h in healths],
        "rss_mb": [h["counters"].get("rss_mb", 0) for h in healths],
        "counters": last["counters"],
        "rates_hz": last["rates_hz"],
        "latency_ms": last["latency_ms"],
        "state": last["state"],
    }


def _sink(vehicle: str, duration_s: float, out: Path) -> int:
    """A remote consumer of every key (as the recorder is) probing the VisionPose latency.

    Writes ``{"n", "latency_ms": {p50, p99, max}}`` to ``out`` at the end.
    """
    lat: list[float] = []

    def on_msg(msg: dict[str, Any], key: str) -> None:
        if msg["schema"] == "tagvio.VisionPose/1":
            lat.append((time.time_ns() - msg["stamp_ns"]) / 1e6)

    with Bus("viz-loadtest-sink", vehicle=vehicle) as bus:
        bus.subscribe(keys.all_keys(vehicle), on_msg)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        stop.wait(duration_s)
    a = np.asarray(lat) if lat else np.zeros(1)
    pct = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    out.write_text(json.dumps({"n": len(lat), "latency_ms": pct}))
    return 0


def main(argv: Sequence[str]) -> int:
    """Run the load test and print its JSON summary."""
    ap = argparse.ArgumentParser(prog="python -m services.viz.loadtest", description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE)
    ap.add_argument("--start-viz", action="store_true", help="start the viz service (mode=save) first")
    ap.add_argument("--out", type=Path, default=Path("viz-loadtest"))
    ap.add_argument(
        "--sink",
        action="store_true",
        help="also run a process subscribed to every key (like the recorder and the detector) that "
        "probes the VisionPose latency remotely: the fair baseline, since Zenoh sends a key over "
        "the wire only when someone remote subscribes to it",
    )
    ap.add_argument("--sink-only", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(list(argv))
    if a.sink_only:
        return _sink(a.vehicle, a.duration, a.sink_only)
    sink = None
    a.out.mkdir(parents=True, exist_ok=True)
    if a.sink:
        sink = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.viz.loadtest",
                "--sink-only",
                str(a.out / "sink.json"),
                "--duration",
                str(a.duration + 2),
                "--vehicle",
                a.vehicle,
            ],
            cwd=REPO,
        )
        time.sleep(4.0)
    proc = None
    if a.start_viz:
        a.out.mkdir(parents=True, exist_ok=True)
        argv_viz = [sys.executable, "-m", "apps.cli", "run", "viz", "--vehicle", a.vehicle, "--rrd"]
        argv_viz += [str(a.out / "viz.rrd"), "--map", str(REPO / "configs/maps/seed-737.yaml")]
        proc = subprocess.Popen(argv_viz, cwd=REPO, env=dict(os.environ), stderr=open(a.out / "viz.log", "w"))  # noqa: SIM115
        time.sleep(4.0)
    try:
        res = run_load(a.duration, rate_hz=a.rate, vehicle=a.vehicle)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=20)
        if sink is not None:
            sink.wait(timeout=30)
    res["viz"] = summarize_health(res.pop("viz_health"))
    if sink is not None:
        res["sink_probe"] = json.loads((a.out / "sink.json").read_text())
    if proc is not None:
        res["viz_exit_code"] = proc.returncode
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
