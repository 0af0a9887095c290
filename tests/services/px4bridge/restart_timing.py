"""Measure a px4bridge restart against the live sim: restart -> bind, -> converged, -> first fused.

Not a test (no assertions): ``.venv/bin/python tests/services/px4bridge/restart_timing.py [N]``
starts a private Zenoh router, the sim and px4bridge (real processes, like the live tests),
joined by a UDP relay that sees both directions; publishes VisionPose at 30 Hz; then N times
kills the bridge (SIGKILL), waits 0.5 s and restarts it. Per restart, from the Popen: the bridge's
"bound to autopilot" and "timesync converged" log lines, its first ODOMETRY through the relay,
and the first sim ODOMETRY whose x variance dropped (the sim's EKF fused vision: the vehicle
stands still, so vision is its only horizontal measurement). The sim's timesync converges in
5 s (timesync_convergence_window 50, PX4: 500 = 50 s) so that, as on a PX4 that has been
flying, it is converged on the killed bridge's answers. Prints each and the medians.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import select
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from tagvio import keys, wire
from tagvio.bus import Bus
from tagvio.ports import free_tcp_port, free_udp_port

PY = sys.executable


class Relay(threading.Thread):
    """sim <-> bridge UDP relay noting (monotonic arrival, ODOMETRY) for both directions."""

    def __init__(self, sim_port: int, bridge_port: int) -> None:
        super().__init__(daemon=True)
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the sim
        self.a.bind(("127.0.0.1", 0))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the bridge
        self.b.bind(("127.0.0.1", 0))
        self.sim, self.bridge = ("127.0.0.1", sim_port), ("127.0.0.1", bridge_port)
        self.from_sim: list[tuple[float, Any]] = []
        self.to_sim: list[float] = []
        self._pa, self._pb = mavlink.MAVLink(None), mavlink.MAVLink(None)
        self._pa.robust_parsing = self._pb.robust_parsing = True

    @property
    def port(self) -> int:
        """Where the sim must send."""
        return int(self.a.getsockname()[1])

    def run(self) -> None:
        """Forward forever (daemon thread)."""
        while True:
            ready, _, _ = select.select([self.a, self.b], [], [], 0.05)
            for s in ready:
                try:
                    data, _ = s.recvfrom(65535)
                except OSError:
                    continue
                now = time.monotonic()
                src, dst, parser = (
                    (self.b, self.bridge, self._pa) if s is self.a else (self.a, self.sim, self._pb)
                )
                odo = [m for m in parser.parse_buffer(data) or [] if m.get_type() == "ODOMETRY"]
                if s is self.a:
                    self.from_sim += [(now, m) for m in odo]
                elif odo:
                    self.to_sim.append(now)
                with contextlib.suppress(OSError):  # the bridge is down (killed)
                    src.sendto(data, dst)

    def first_fused(self, after: float) -> float | None:
        """Arrival of the first sim ODOMETRY after ``after`` whose x variance dropped by 10 %."""
        got = [(t, m.pose_covariance[0]) for t, m in list(self.from_sim) if t > after]
        for (_, v0), (t1, v1) in itertools.pairwise(got):
            if v1 < 0.9 * v0:
                return t1
        return None


def pose(seq: int) -> dict[str, Any]:
    """A still vehicle at the sim's start position, captured 20 ms ago."""
    msg = wire.header("tagvio.VisionPose/1", stamp_ns=time.time_ns() - 20_000_000, seq=seq, source="est")
    msg.update(
        estimator="truth", valid=True, p=[0.0, 0.0, 0.0], q=[1.0, 0.0, 0.0, 0.0],
        cov=[1e-4 if i % 7 == 0 else 0.0 for i in range(36)], quality=90, n_used=5, n_tags=5,
        reset_counter=0, compute_ms=1.0, candidates=[],
    )  # fmt: skip
    return msg


class Bridge:
    """One px4bridge process; its log lines of interest are timestamped on arrival."""

    def __init__(self, bridge_port: int, env: dict[str, str]) -> None:
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [PY, "-m", "tagvio.cli", "run", "px4bridge", "--set", f"connection=udpin:127.0.0.1:{bridge_port}"],
            env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        self.events: dict[str, float] = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            for key, text in (("bound", "bound to autopilot"), ("converged", "timesync converged")):
                if text in line and key not in self.events:
                    self.events[key] = time.monotonic()


def main(n: int) -> None:
    """Start everything, restart the bridge n times, print the timings."""
    zport, sim_port, bridge_port = free_tcp_port(), free_udp_port(), free_udp_port()
    env = {**os.environ, "TAGVIO_ZENOH_CONNECT": f"tcp/127.0.0.1:{zport}"}
    relay = Relay(sim_port, bridge_port)
    relay.start()
    procs = [
        subprocess.Popen(
            [PY, "-m", "tagvio.cli", "run", "router", "--listen", f"tcp/127.0.0.1:{zport}"], env=env
        ),
    ]
    time.sleep(1.0)
    procs.append(
        subprocess.Popen(
            [
                PY,
                "-m",
                "tagvio.cli",
                "run",
                "sim",
                "--set",
                f"mavlink_remote=127.0.0.1:{relay.port}",
                "--set",
                f"mavlink_bind=127.0.0.1:{sim_port}",
                "--set",
                "timesync_convergence_window=50",
            ],
            env=env,
            stderr=subprocess.DEVNULL,
        )
    )
    os.environ["TAGVIO_ZENOH_CONNECT"] = env["TAGVIO_ZENOH_CONNECT"]
    rows: list[tuple[float, float, float, float]] = []
    with Bus("restart-timing") as bus:
        pub = bus.publisher(keys.vo("uav0", "main"))
        stop = threading.Event()

        def publish() -> None:
            for seq in itertools.count(1):
                if stop.is_set():
                    return
                pub.put(pose(seq))
                time.sleep(1 / 30)

        threading.Thread(target=publish, daemon=True).start()
        bridge = Bridge(bridge_port, env)
        time.sleep(8.0)  # the sim's own timesync converges on the bridge's answers (50 samples at 10 Hz)
        for _ in range(n):
            bridge.proc.send_signal(signal.SIGKILL)
            bridge.proc.wait()
            time.sleep(0.5)
            bridge = Bridge(bridge_port, env)
            t0 = bridge.t0
            deadline = t0 + 10.0
            fused = None
            while time.monotonic() < deadline and (fused is None or "converged" not in bridge.events):
                time.sleep(0.05)
                fused = relay.first_fused(max([t for t in relay.to_sim if t > t0][:1], default=math.inf))
            odo = min((t for t in relay.to_sim if t > t0), default=math.nan)
            ev = bridge.events
            row = (
                ev.get("bound", math.nan) - t0,
                ev.get("converged", math.nan) - t0,
                odo - t0,
                (fused if fused is not None else math.nan) - t0,
            )
            rows.append(row)
            print(
                "restart -> bound {:.2f} s, converged {:.2f} s, first ODOMETRY {:.2f} s, first fused {:.2f} s".format(
                    *row
                )
            )
            time.sleep(3.0)
        stop.set()
        bridge.proc.send_signal(signal.SIGTERM)
        bridge.proc.wait(5)
    for p in reversed(procs):
        p.send_signal(signal.SIGTERM)
        p.wait(5)
    med = [statistics.median(col) for col in zip(*rows, strict=True)]
    print(
        f"median of {n}: bound %.2f s, converged %.2f s, first ODOMETRY %.2f s, first fused %.2f s"
        % tuple(med)
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
