"""Restart -> first Detections of the detector service, measured against a live camera stand-in.

usage: python tests/services/detector/restart_time.py [N] [TREE ...]

A private router on a free loopback port; this process plays the camera: CameraInfo served
(latched) and published at 1 Hz, 720x480 mono8 Frames of a view of seed-737 (32 tags) at
30 Hz. Each start: Popen ``tagvio run detector --set map=configs/maps/seed-737.yaml`` in the
tree, time to its first Detections and to the first with poses, then kill -9 (as in the
robustness issue). With several trees (e.g. a checkout of an older commit) the starts
alternate between them, so that they see the same machine load. Prints medians.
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

import numpy as np

REPO = Path(__file__).resolve().parents[3]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from conftest import Inbox, _wait_port  # noqa: E402

from services.detector.synthetic import map_view, render  # noqa: E402
from tagvio import keys, wire  # noqa: E402
from tagvio.bus import Bus  # noqa: E402
from tagvio.camera_model import CameraModel  # noqa: E402
from tagvio.geometry import transform  # noqa: E402
from tagvio.ports import free_tcp_port  # noqa: E402
from tagvio.tagmap import load_map  # noqa: E402

K = np.array([[600.0, 0.0, 360.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
DETECTOR = ["-m", "tagvio.cli", "run", "detector", "--set", "map=configs/maps/seed-737.yaml"]


def _camera(bus: Bus, stop: threading.Event) -> None:
    """Frames at 30 Hz, CameraInfo served and published at 1 Hz, until ``stop``."""
    tag_map = load_map(REPO / "configs/maps/seed-737.yaml")
    T_WC = transform(np.eye(3), [1.3, 1.1, -0.9])  # nadir, 0.9 m over the map (map z down)
    img = render(K, 720, 480, map_view(tag_map, K, 720, 480, T_WC)).tobytes()
    cam = CameraModel(720, 480, K, np.zeros(5), name="down")
    info = wire.header("tagvio.CameraInfo/1", stamp_ns=time.time_ns(), seq=1, source="camera")
    info.update(cam.to_message_fields())
    info_bytes = wire.encode(info)
    bus.serve(keys.camera_info("uav0", "down"), lambda: info_bytes)
    info_pub = bus.publisher(keys.camera_info("uav0", "down"))
    pub = bus.publisher(keys.image("uav0", "down"), heavy=True)
    t_next = time.monotonic()
    k = 0
    while not stop.is_set():
        frame = wire.header("tagvio.Frame/1", stamp_ns=time.time_ns(), seq=pub.next_seq(), source="camera")
        frame.update(camera="down", width=720, height=480, encoding="mono8", data=img)
        pub.put_bytes(wire.encode(frame, check=False))
        if k % 30 == 0:
            info_pub.put({**info, "seq": info_pub.next_seq(), "stamp_ns": time.time_ns()})
        k += 1
        t_next += 1.0 / 30.0
        stop.wait(max(0.0, t_next - time.monotonic()))


def main(argv: list[str]) -> int:
    """Measure; print one line per tree (medians and every start)."""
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
    res: dict[Path, tuple[list[float], list[float]]] = {t: ([], []) for t in trees}
    try:
        _wait_port(port, 15.0)
        with Bus("camera") as bus:
            dets = Inbox()
            bus.subscribe(keys.detections("uav0"), dets.put, expect="tagvio.Detections/1")
            cam = threading.Thread(target=_camera, args=(bus, stop), daemon=True)
            cam.start()
            time.sleep(1.0)
            for _ in range(n):
                for tree in trees:
                    dets.items.clear()
                    t0 = time.monotonic()
                    p = subprocess.Popen(
                        [py, *DETECTOR],
                        cwd=tree,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                    try:
                        first = dets.wait_for(lambda m: True, 10.0)
                        t1 = time.monotonic()
                        posed = dets.wait_for(lambda m: bool(m["tags"]) and "poses" in m["tags"][0], 10.0)
                        t2 = time.monotonic()
                    finally:
                        p.send_signal(signal.SIGKILL)
                        p.wait()
                    if first is None or posed is None:
                        print(f"{tree}: no Detections with poses within 10 s", file=sys.stderr)
                        return 1
                    res[tree][0].append(t1 - t0)
                    res[tree][1].append(t2 - t0)
                    time.sleep(0.3)
            stop.set()
            cam.join()
    finally:
        router.terminate()
        router.wait()
    print(f"{n} starts per tree; load average {os.getloadavg()[0]:.2f} at the end")
    for tree, (first_t, posed_t) in res.items():
        print(
            f"{tree}: first Detections median {statistics.median(first_t):.3f} s, with poses median "
            f"{statistics.median(posed_t):.3f} s [{' '.join(f'{t:.3f}' for t in posed_t)}]"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
