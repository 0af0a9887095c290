"""A process on the bus for test_bus: ``sub N``, ``pub N`` or ``garbage N`` on the Detections key.

Run by tests/core/test_bus.py as separate processes so that the exchange crosses real
Zenoh sessions; the subscriber prints one JSON line with what it received.
"""

from __future__ import annotations

import json
import sys
import time

import zenoh
from samples import sample_messages

from tagvio import keys
from tagvio.bus import Bus, BusProfile


def wait_for_subscriber(session: zenoh.Session, key: str, timeout: float = 60.0) -> None:
    """Until the subscriber's interest has reached this session (a fixed sleep lost the first
    messages on a loaded machine): a probe publisher on the key reports a match."""
    probe = session.declare_publisher(key)
    deadline = time.monotonic() + timeout
    while not probe.matching_status.matching:
        if time.monotonic() > deadline:
            raise SystemExit(f"no subscriber matched {key} in {timeout:.0f} s")
        time.sleep(0.02)
    probe.undeclare()


def main() -> int:
    role, n = sys.argv[1], int(sys.argv[2])
    key = keys.detections("bustest")
    if role == "sub":
        seqs: list[int] = []
        with Bus("sub", vehicle="bustest") as bus:
            bus.start_health()
            bus.subscribe(key, lambda m, _k: seqs.append(m["seq"]), expect="tagvio.Detections/1")
            print("ready", flush=True)
            deadline = time.monotonic() + 60
            while len(seqs) < n and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.5)  # let the garbage publisher finish and a Health go out
            print(
                json.dumps(
                    {
                        "received": len(seqs),
                        "in_order": seqs == sorted(seqs),
                        "unique": len(set(seqs)),
                        "bad_input": bus.stats.counter("bad_input"),
                        "bad_msgpack": bus.stats.counter("bad_input.msgpack"),
                        "bad_invalid": bus.stats.counter("bad_input.invalid"),
                    }
                ),
                flush=True,
            )
        return 0
    if role == "pub":
        with Bus("pub", vehicle="bustest") as bus:
            pub = bus.publisher(key)
            wait_for_subscriber(bus.session, key)
            msg = sample_messages()["tagvio.Detections/1"]
            for _ in range(n):
                msg["seq"] = pub.next_seq()
                pub.put(msg)
            time.sleep(0.5)
        return 0
    session = zenoh.open(BusProfile.from_env().to_config())
    pub = session.declare_publisher(key)
    wait_for_subscriber(session, key)
    bad = sample_messages()["tagvio.Detections/1"]
    bad["tags"] = "not a list"
    import msgpack

    for i in range(n):
        pub.put(bytes([0xC1, i % 256, 0xFF]) if i % 2 else msgpack.packb(bad))
    time.sleep(0.5)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
