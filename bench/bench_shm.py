"""Frames between two processes on one host: Zenoh shared memory against today's copy.

A publisher process puts a 720x480 mono8 Frame (msgpack, as ``tagvio.bus.Publisher`` does)
at 20 Hz to a subscriber process that decodes it (``wire.decode``, as the detector does);
peer to peer on loopback. ``copy``: shared memory off in both (``TAGVIO_ZENOH_SHM=0``):
the bytes through the socket; ``zenoh``: Zenoh 1.10's own transport optimisation (on by
default: it copies every big payload into a pool of its own); ``shm``: the payload put
from our pool (``tagvio.bus.shm_provider``, one copy into it), mapped by the subscriber. Per mode: publish -> decoded latency p50/p99
(the stamp in the Frame against the subscriber's clock, one host) and the CPU ms per frame
of each process. ZShm has no buffer protocol in the Python binding (1.10): the subscriber
still copies the payload out once (``to_bytes``), so the saving is the socket path.

``python -m bench.bench_shm`` runs both modes and prints the table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
W, H = 720, 480


def publish(endpoint: str, n: int, rate_hz: float, shm: bool) -> dict[str, float]:
    """Put ``n`` Frames at ``rate_hz`` through a heavy ``Bus.publisher`` (this process listens on
    ``endpoint``); ``shm``: from our pool, else as bytes (Zenoh's own pool unless the env says 0)."""
    from tagvio import wire
    from tagvio.bus import Bus, BusProfile

    prof = BusProfile(
        mode="peer", connect=(), listen=(endpoint,), shm=os.environ.get("TAGVIO_ZENOH_SHM") != "0"
    )
    img = np.random.default_rng(1).integers(0, 255, (H, W), dtype=np.uint8).tobytes()
    with Bus("bench-shm", profile=prof) as bus:
        pub = bus.publisher("bench/shm/frame", heavy=True)
        if not shm:
            pub._shm = None  # the bytes as they are: Zenoh's own pool (or none) decides
        time.sleep(2.0)  # the subscriber connects
        cpu0 = time.process_time()
        for i in range(n):
            t = time.time_ns()
            msg = {**wire.header("tagvio.Frame/1", stamp_ns=t, seq=i + 1, source="bench")}
            msg.update(camera="down", width=W, height=H, encoding="mono8", data=img)
            pub.put(msg, check=False)
            time.sleep(max(0.0, 1.0 / rate_hz - (time.time_ns() - t) / 1e9))
        cpu = (time.process_time() - cpu0) * 1e3 / n
        full = bus.stats.counter("shm_full")
        time.sleep(1.0)
    return {"pub_cpu_ms_per_frame": cpu, "shm_full": full}


def subscribe(endpoint: str, n: int) -> dict[str, Any]:
    """Decode ``n`` Frames; latency and CPU ms per frame, and how many came from shared memory."""
    import zenoh

    from tagvio import wire
    from tagvio.bus import BusProfile

    shm = os.environ.get("TAGVIO_ZENOH_SHM") != "0"
    session = zenoh.open(BusProfile(mode="peer", connect=(endpoint,), shm=shm).to_config())
    lat: list[float] = []
    mapped = [0]
    done = threading.Event()
    cpu0 = [0.0]

    def on(sample: zenoh.Sample) -> None:
        if sample.payload.as_shm() is not None:
            mapped[0] += 1
        msg = wire.decode(sample.payload.to_bytes(), "tagvio.Frame/1")
        if not lat:
            cpu0[0] = time.process_time()
        lat.append((time.time_ns() - msg["stamp_ns"]) / 1e6)
        if len(lat) >= n:
            done.set()

    session.declare_subscriber("bench/shm/frame", on)
    done.wait(120.0)
    cpu = (time.process_time() - cpu0[0]) * 1e3 / max(1, len(lat) - 1)
    session.close()
    return {
        "n": len(lat),
        "from_shm": mapped[0],
        "p50_ms": float(np.percentile(lat, 50)) if lat else float("nan"),
        "p99_ms": float(np.percentile(lat, 99)) if lat else float("nan"),
        "sub_cpu_ms_per_frame": cpu,
    }


def _mode(shm: bool, ours: bool, n: int, rate_hz: float) -> dict[str, Any]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    env = {**os.environ, "TAGVIO_ZENOH_SHM": "1" if shm else "0", "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "bench.bench_shm",
        "--endpoint",
        endpoint,
        "--n",
        str(n),
        "--rate",
        str(rate_hz),
    ]
    pub = subprocess.Popen(
        [*cmd, "--role", "pub", *(["--shm"] if ours else [])], env=env, cwd=REPO, stdout=subprocess.PIPE
    )
    time.sleep(0.5)
    sub = subprocess.run(
        [*cmd, "--role", "sub"], env=env, cwd=REPO, capture_output=True, text=True, timeout=180
    )
    out, _ = pub.communicate(timeout=60)
    res = json.loads(sub.stdout.strip().splitlines()[-1])
    res.update(json.loads(out.decode().strip().splitlines()[-1]))
    return res


def run(quick: bool = False) -> dict[str, Any]:
    """Both modes, one after the other, at 20 Hz."""
    n = 100 if quick else 400
    out: dict[str, Any] = {"rate_hz": 20.0, "frame_bytes": W * H}
    for name, env_shm, ours in (("copy", False, False), ("zenoh", True, False), ("shm", True, True)):
        out[name] = _mode(env_shm, ours, n, 20.0)
    out["adopted"] = out["shm"]["from_shm"] > 0
    return out


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    lines = [
        f"720x480 mono8 Frame between two processes at {r['rate_hz']:g} Hz (publish -> decoded):",
        "| mode | frames | from shm | p50 ms | p99 ms | pub CPU ms/frame | sub CPU ms/frame |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in ("copy", "zenoh", "shm"):
        m = r[name]
        lines.append(
            f"| {name} | {m['n']} | {m['from_shm']} | {m['p50_ms']:.2f} | {m['p99_ms']:.2f} | "
            f"{m['pub_cpu_ms_per_frame']:.3f} | {m['sub_cpu_ms_per_frame']:.3f} |"
        )
    return lines


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m bench.bench_shm")
    ap.add_argument("--role", choices=("pub", "sub"))
    ap.add_argument("--endpoint")
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--shm", action="store_true")
    a = ap.parse_args()
    if a.role == "pub":
        print(json.dumps(publish(a.endpoint, a.n, a.rate, a.shm)), flush=True)
    elif a.role == "sub":
        print(json.dumps(subscribe(a.endpoint, a.n - 5)), flush=True)
    else:
        print("\n".join(table(run())))
