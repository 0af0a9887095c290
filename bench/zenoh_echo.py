"""Zenoh's own round trip between two processes: a Frame out, a Detections-sized reply back.

    python -m bench.zenoh_echo REPLY_BYTES

A child process on the bench's router (TAGVIO_ZENOH_CONNECT) that answers every sample on
``bench/echo/frame`` with REPLY_BYTES on ``bench/echo/reply``, from Zenoh's callback: no
decoding, no thread hand-over, no work. The round trip to it (:class:`ZenohEcho`, the frame
from shared memory as the camera sends it) is the transport a detector service cannot avoid
on this machine: what is left of the service's round trip after it and the bare detect is
the service's own (decoding, hand-overs, assembly, encoding).
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bench import end_child

REPO = Path(__file__).resolve().parent.parent
FRAME_KEY = "bench/echo/frame"
REPLY_KEY = "bench/echo/reply"


class ZenohEcho:
    """A :mod:`bench.zenoh_echo` child; ``round_trip(payload)`` times one frame out and the reply back."""

    def __init__(self, bus: Any, reply_bytes: int) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "bench.zenoh_echo", str(reply_bytes)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._proc.stdout is not None
        if self._proc.stdout.readline().strip() != "ready":
            self.close()
            raise RuntimeError("bench.zenoh_echo did not start")
        self._cv = threading.Condition()
        self._replies = 0
        self._sub = bus.declare_subscriber(REPLY_KEY, self._on_reply)
        self._pub = bus.publisher(FRAME_KEY, heavy=True)
        deadline = time.monotonic() + 10.0  # until a reply comes: both subscriptions are known
        while math.isnan(self.round_trip(b"x")) and time.monotonic() < deadline:
            pass

    def _on_reply(self, _sample: Any) -> None:
        with self._cv:
            self._replies += 1
            self._cv.notify()

    def round_trip(self, payload: bytes) -> float:
        """ms from putting ``payload`` (from shared memory when big) to the reply's arrival here;
        NaN when none came within 2 s."""
        with self._cv:
            n = self._replies
        t0 = time.perf_counter()
        self._pub.put_bytes(payload)
        with self._cv:
            ok = self._cv.wait_for(lambda: self._replies > n, timeout=2.0)
        return (time.perf_counter() - t0) * 1e3 if ok else float("nan")

    def close(self) -> None:
        """Undeclare here and end the child."""
        if hasattr(self, "_sub"):
            self._sub.undeclare()
            self._pub.close()
        self._proc.terminate()
        end_child(self._proc)


def main(argv: list[str]) -> int:
    """The child: reply to every frame from the callback until terminated."""
    import signal

    from tagvio.bus import Bus

    reply = bytes(int(argv[0]))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Bus("bench-echo") as bus:
        pub = bus.session.declare_publisher(REPLY_KEY, express=True)
        sub = bus.declare_subscriber(FRAME_KEY, lambda _s: pub.put(reply))
        print("ready", flush=True)
        stop.wait()
        sub.undeclare()
        pub.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
