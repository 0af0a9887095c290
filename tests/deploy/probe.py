"""A measuring subscriber for the offload tests: per key, latency (arrival - stamp_ns) and bytes.

``probe.py --config PROFILE --key K [--key K2] --seconds S`` prints one JSON line at the end:
``{key: {"n", "bytes", "lat_ms_p50", "lat_ms_p99", "ids"}}`` (``ids``: sorted tag ids seen in
Detections; ``valid``: valid VisionPose count; ``armed``/``max_height``: Truth). SIGTERM ends it
early (results still printed). Both ends run on one host clock (network
namespaces share it), so arrival - capture stamp is a true latency.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np
import zenoh

from tagvio import wire
from tagvio.bus import BusProfile


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--key", action="append", required=True)
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    stats: dict[str, dict] = {}
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        now = time.time_ns()
        raw = s.payload.to_bytes()
        key = str(s.key_expr)
        try:
            msg = wire.decode(raw)
        except Exception:
            return
        with lock:
            d = stats.setdefault(key, {"lat": [], "bytes": 0, "ids": set(), "valid": 0, "enc": set()})
            d["lat"].append((now - msg["stamp_ns"]) / 1e6)
            d["bytes"] += len(raw)
            for t in msg.get("tags", []) or []:
                d["ids"].add(int(t["id"]))
            if msg.get("valid"):
                d["valid"] += 1
            if "encoding" in msg:
                d["enc"].add(str(msg["encoding"]))
            if msg.get("armed"):
                d["armed"] = d.get("armed", 0) + 1
            if msg.get("schema") == "tagvio.Truth/1":
                d["max_height"] = max(d.get("max_height", 0.0), -float(msg["p"][2]))

    session = zenoh.open(BusProfile(config_file=a.config).to_config())
    subs = [session.declare_subscriber(k, on_sample) for k in a.key]
    print("SUBSCRIBED", flush=True)
    t0 = time.monotonic()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # stop early, still print the results
    stop.wait(a.seconds)
    span = time.monotonic() - t0
    for s in subs:
        s.undeclare()
    session.close()
    out = {}
    with lock:
        for k, d in stats.items():
            lat = np.array(d["lat"])
            out[k] = {
                "n": len(lat),
                "rate_hz": round(len(lat) / span, 2),
                "bytes_per_s": round(d["bytes"] / span),
                "lat_ms_p50": round(float(np.percentile(lat, 50)), 2),
                "lat_ms_p99": round(float(np.percentile(lat, 99)), 2),
                "ids": sorted(d["ids"]),
                "valid": d["valid"],
                "encodings": sorted(d["enc"]),
                "armed": d.get("armed", 0),
                "max_height": round(d.get("max_height", 0.0), 3),
            }
    print("RESULT " + json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
