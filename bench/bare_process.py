"""The bare detector behind a process boundary: the floor of any detector service's round trip.

    python -m bench.bare_process SHM_NAME WIDTH HEIGHT

A child process that holds a bare ``pupil_apriltags.Detector`` and, for every byte read on
stdin, detects on the mono8 image in the shared-memory block ``SHM_NAME`` and answers with
one byte on stdout. Nothing else: no Zenoh, no messages, no map, no poses. The round trip to
it (:class:`BareProcess`) costs what a detector in another process pays on this machine
whatever its transport: the copy into shared memory, two pipe wake-ups, and the detect
itself run by a process that slept since its last frame. Whether such a process detects
slowly on this VM is what it measures (it did not: 0.96-1.15 x the bare in the bench's own
process; bench/README.md). The detector service's round trip is measured against it as
well as against the bare detect run in the bench's own process.
"""

from __future__ import annotations

import subprocess
import sys
import time
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np

from bench import end_child

REPO = Path(__file__).resolve().parent.parent


class BareProcess:
    """A :mod:`bench.bare_process` child and its shared image; ``round_trip(img)`` times one detect."""

    def __init__(self, width: int, height: int) -> None:
        self._shm = shared_memory.SharedMemory(create=True, size=width * height)
        self._img: np.ndarray = np.ndarray((height, width), dtype=np.uint8, buffer=self._shm.buf)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "bench.bare_process", self._shm.name, str(width), str(height)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        if self._ask() != b"r":  # the child's detector is built
            raise RuntimeError("bench.bare_process did not start")

    def _ask(self) -> bytes:
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write(b"d")
        self._proc.stdin.flush()
        return self._proc.stdout.read(1)

    def round_trip(self, img: np.ndarray) -> float:
        """ms from handing ``img`` over (its copy into shared memory) to the child's answer."""
        t0 = time.perf_counter()
        np.copyto(self._img, img)
        if not self._ask():
            raise RuntimeError("bench.bare_process ended")
        return (time.perf_counter() - t0) * 1e3

    def close(self) -> None:
        """End the child (EOF on its stdin) and free the shared memory."""
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        end_child(self._proc)
        del self._img
        self._shm.close()
        self._shm.unlink()


def main(argv: list[str]) -> int:
    """The child: answer ``r`` once built, then one byte (tags found, mod 256) per request."""
    from bench.bench_detector import _bare, _dispose_pupil
    from services.detector.config import Config

    name, width, height = argv[0], int(argv[1]), int(argv[2])
    shm = shared_memory.SharedMemory(name=name)
    # attached, not owned: Python 3.11 registers it all the same, and its tracker would unlink it
    resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    img = np.ndarray((height, width), dtype=np.uint8, buffer=shm.buf)
    det = _bare(Config())
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    first = True
    try:
        while inp.read(1):
            if first:
                out.write(b"r")
                first = False
            else:
                out.write(bytes([len(det.detect(img)) % 256]))
            out.flush()
    finally:
        _dispose_pupil(det)
        del img
        shm.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
