"""Restart -> first Frame of the sim camera service, measured against a live Truth stream.

usage: python tests/services/camera/restart_time.py [N] [TREE ...]

A private router on a free loopback port; this process plays the simulator: Truth at
100 Hz (stamped with the wall clock, body 1 m over the seed map). Each start: Popen
``tagvio run camera --source sim`` (default config: seed-737, QR01 camera, noise and
vignetting on) in the tree, time to its first Frame stamped after the start, then kill -9
(as in the robustness issue). With several trees (e.g. a checkout of an older commit) the
starts alternate between them, so that they see the same machine load. Prints medians.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from conftest import Inbox, _wait_port  # noqa: E402

from tagvio import keys, wire  # noqa: E402
from tagvio.bus import Bus  # noqa: E402
from tagvio.ports import free_tcp_port  # noqa: E402

CAMERA = ["-m", "tagvio.cli", "run", "camera", "--source", "sim"]


def _sim(bus: Bus, stop: threading.Event) -> None:
    """Truth at 100 Hz until ``stop``."""
    pub = bus.publisher(keys.truth("uav0"))
    t_next = time.monotonic()
    while not stop.is_set():
        msg = wire.header("tagvio.Truth/1", stamp_ns=time.time_ns(), seq=pub.next_seq(), source="sim")
        msg.update(p=[2.0, 1.5, -1.0], q=[1.0, 0.0, 0.0, 0.0], v=[0.0, 0.0, 0.0], w=[0.0, 0.0, 0.0])
        pub.put(msg)
        t_next += 0.01
        stop.wait(max(0.0, t_next - time.monotonic()))


def main(argv: list[str]) -> int:
    """Measure; print one line per tree (median and every start)."""
    n = int(argv[0]) if argv else 7
    trees = [Path(t).resolve() for t in argv[1:]] or [REPO]
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    os.environ["TAGVIO_ZENOH_CONNECT"] = endpoint
    py = sys.executable
    router = subprocess.Popen(
        [py, "-m", "tagvio.cli", "run", "router", "--listen", endpoint],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    stop = threading.Event()
    res: dict[Path, list[float]] = {t: [] for t in trees}
    try:
        _wait_port(port, 15.0)
        with Bus("sim") as bus:
            frames = Inbox()
            bus.subscribe(keys.image("uav0"), frames.put, expect="tagvio.Frame/1")
            sim = threading.Thread(target=_sim, args=(bus, stop), daemon=True)
            sim.start()
            time.sleep(1.0)
            for _ in range(n):
                for tree in trees:
                    frames.items.clear()
                    t0, start_ns = time.monotonic(), time.time_ns()
                    p = subprocess.Popen(
                        [py, *CAMERA], cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
                    )
                    try:
                        # a frame of the previous (killed) instance may still be on its way
                        first = frames.wait_for(lambda m, s=start_ns: m["stamp_ns"] >= s, 10.0)
                        t1 = time.monotonic()
                    finally:
                        p.send_signal(signal.SIGKILL)
                        p.wait()
                    if first is None:
                        print(f"{tree}: no Frame within 10 s", file=sys.stderr)
                        return 1
                    res[tree].append(t1 - t0)
                    time.sleep(0.3)
            stop.set()
            sim.join()
    finally:
        router.terminate()
        router.wait()
    print(f"{n} starts per tree; load average {os.getloadavg()[0]:.2f} at the end")
    for tree, ts in res.items():
        print(
            f"{tree}: first Frame median {statistics.median(ts):.3f} s [{' '.join(f'{t:.3f}' for t in ts)}]"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
