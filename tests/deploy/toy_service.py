"""A minimal service process for the ``tagvio up`` tests: a real Bus, Health every 0.2 s.

``python tests/deploy/toy_service.py --name N [--vehicle V] [--exit-after S] [--code C]``
prints a line, reports Health as instance N, and runs until SIGINT/SIGTERM (exit 0) or,
with ``--exit-after``, exits with ``--code`` after S seconds.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tagvio.bus import Bus


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--name", required=True)
    ap.add_argument("--vehicle", default="uav0")
    ap.add_argument("--exit-after", type=float)
    ap.add_argument("--code", type=int, default=0)
    a = ap.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Bus("toy", vehicle=a.vehicle, instance=a.name, health_period_s=0.2) as bus:
        bus.stats.set_state("ok")
        bus.start_health()
        print(f"toy {a.name} running on {a.vehicle}", flush=True)
        if stop.wait(a.exit_after) if a.exit_after is not None else stop.wait():
            print(f"toy {a.name} got a stop signal", flush=True)
            return 0
    print(f"toy {a.name} exiting with {a.code}", flush=True)
    return a.code


if __name__ == "__main__":
    sys.exit(main())
