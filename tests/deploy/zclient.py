"""A Zenoh client process for the security tests: open a session from a profile, then sub or pub.

``zclient.py sub --config F --key K --seconds S`` prints ``OPEN ok`` (or ``OPEN failed: ...``
and exits 3), then ``RECV <key> <payload>`` per sample for S seconds.
``zclient.py pub --config F --key K [--key K2] --count N`` prints ``OPEN ok`` and puts N
payloads ``<user>:<i>`` on every key, ``PUT <key> <i>`` per put.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import zenoh

from tagvio.bus import BusProfile


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["sub", "pub"])
    ap.add_argument("--config", required=True)
    ap.add_argument("--key", action="append", required=True)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--tag", default="x")
    ap.add_argument("--override", action="append", default=[], help="json5 path=value inserted in the config")
    a = ap.parse_args()
    cfg = BusProfile(config_file=a.config).to_config()
    cfg.insert_json5("connect/timeout_ms", "3000")
    for item in a.override:
        path, _, value = item.partition("=")
        cfg.insert_json5(path, value)
    try:
        session = zenoh.open(cfg)
    except Exception as err:
        print(f"OPEN failed: {err}", flush=True)
        return 3
    print("OPEN ok", flush=True)
    try:
        if a.mode == "sub":
            for k in a.key:
                session.declare_subscriber(
                    k, lambda s: print(f"RECV {s.key_expr} {s.payload.to_bytes().decode()}", flush=True)
                )
            print("SUBSCRIBED", flush=True)
            time.sleep(a.seconds)
        else:
            pubs = [session.declare_publisher(k) for k in a.key]
            time.sleep(0.5)  # let the declarations reach the router
            for i in range(a.count):
                for k, p in zip(a.key, pubs, strict=True):
                    p.put(json.dumps(f"{a.tag}:{i}"))
                    print(f"PUT {k} {i}", flush=True)
                time.sleep(0.02)
            time.sleep(0.5)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
