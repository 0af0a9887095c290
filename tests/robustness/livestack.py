"""A live tagvio stack of real processes for fault tests and the restart benchmark.

sim (PX4-like autopilot, UDP MAVLink) <-> a UDP relay in this process (it timestamps every
ODOMETRY the bridge sends and the sim's own ODOMETRY, and can drop and delay datagrams) <->
px4bridge; camera (source sim, 15 Hz) -> detector -> estimator -> px4bridge; recorder. The
vehicle (qr01-mast.yaml: qr01 with its camera on a 0.6 m mast) stands on the floor, unarmed:
the camera sees the tags and the sim's EKF fuses vision as in flight, without the take-off.
Used by tests/robustness/test_live_faults.py and bench/bench_restart.py.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import random
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

from conftest import Procs
from pymavlink.dialects.v20 import common as mavlink

from apps.up import ServiceSpec, Supervisor
from apps.up import Stack as UpStack
from tagvio import keys
from tagvio.bus import Bus
from tagvio.ports import free_udp_port

MAP = "configs/maps/seed-737.yaml"
VEHICLE = str(Path(__file__).resolve().parent / "qr01-mast.yaml")  # camera 0.6 m above the body


class Relay:
    """UDP relay sim <-> bridge recording (wall time, message) for both directions.

    ``loss`` (probability per datagram, each way) and ``jitter_s`` (each datagram delayed by
    U(0, jitter_s), so datagrams overtake each other) make it a faulty link; seeded.
    """

    def __init__(self, sim_port: int, bridge_port: int, seed: int = 0) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the sim
        self.a.bind(("127.0.0.1", 0))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the bridge
        self.b.bind(("127.0.0.1", 0))
        self.sim = ("127.0.0.1", sim_port)
        self.bridge = ("127.0.0.1", bridge_port)
        self.to_sim: list[tuple[float, Any]] = []
        self.from_sim: list[tuple[float, Any]] = []
        self.loss = 0.0
        self.jitter_s = 0.0
        self.odometry_delivered: list[float] = []  # when each bridge ODOMETRY reached the sim
        self.odometry_lost = 0
        self._rng = random.Random(seed)
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int], bool]] = []
        self._n = 0
        self._pa, self._pb = mavlink.MAVLink(None), mavlink.MAVLink(None)
        self._pa.robust_parsing = self._pb.robust_parsing = True
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    @property
    def port(self) -> int:
        """Where the sim must send."""
        return int(self.a.getsockname()[1])

    def _forward(
        self, sock: socket.socket, data: bytes, dst: tuple[str, int], odometry: bool, now: float
    ) -> None:
        if self.loss and self._rng.random() < self.loss:
            self.odometry_lost += odometry
            return
        self._n += 1
        heapq.heappush(
            self._queue, (now + self._rng.uniform(0.0, self.jitter_s), self._n, sock, data, dst, odometry)
        )

    def _release(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, sock, data, dst, odometry = heapq.heappop(self._queue)
            with contextlib.suppress(OSError):  # the peer is down (killed): ICMP unreachable
                sock.sendto(data, dst)
                if odometry:
                    self.odometry_delivered.append(now)

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            wait = 0.05 if not self._queue else max(0.0, min(0.05, self._queue[0][0] - time.monotonic()))
            ready, _, _ = select.select([self.a, self.b], [], [], wait)
            for s in ready:
                try:
                    data, _ = s.recvfrom(65535)
                except OSError:
                    continue
                now = time.monotonic()
                if s is self.a:
                    with_sim = self._pa.parse_buffer(data) or []
                    self.from_sim += [(now, m) for m in with_sim if m.get_type() == "ODOMETRY"]
                    self._forward(self.b, data, self.bridge, False, now)
                else:
                    msgs = [m for m in self._pb.parse_buffer(data) or [] if m.get_type() == "ODOMETRY"]
                    self.to_sim += [(now, m) for m in msgs]
                    self._forward(self.a, data, self.sim, bool(msgs), now)
            self._release(time.monotonic())

    def __enter__(self) -> Relay:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(2)
        self.a.close()
        self.b.close()

    def odometry_since(self, t: float) -> list[tuple[float, Any]]:
        """Bridge ODOMETRY that reached the relay after monotonic time t."""
        return [x for x in list(self.to_sim) if x[0] > t]

    def wait_fused(self, after: float, timeout: float) -> float | None:
        """Arrival of the first sim ODOMETRY after ``after`` whose x variance dropped.

        Only a measurement shrinks the EKF's horizontal variance, and the one horizontal
        measurement of a vehicle standing still is vision (its fake-position fusion starts only
        after EKF2_NOAID_TOUT = 5 s without aiding, longer than any outage here), so the first
        drop is the first vision sample the autopilot fused after the restart.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = [(t, m.pose_covariance[0]) for t, m in list(self.from_sim) if t > after]
            for (_, v0), (t1, v1) in itertools.pairwise(got):
                if v1 < 0.9 * v0:
                    return t1
            time.sleep(0.02)
        return None

    def wait_odometry(self, after: float, timeout: float) -> float | None:
        """Arrival time of the first bridge ODOMETRY after ``after``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.odometry_since(after)
            if got:
                return got[0][0]
            time.sleep(0.01)
        return None


def service_args(name: str, bridge_port: int, sim_port: int, relay_port: int, out: Path) -> list[str]:
    return {
        "sim": [
            "--airframe",
            VEHICLE,
            "--set",
            f"mavlink_bind=127.0.0.1:{sim_port}",
            "--set",
            f"mavlink_remote=127.0.0.1:{relay_port}",
        ],
        "camera": ["--source", "sim", "--set", "rate_hz=15", "--set", f"vehicle={VEHICLE}"],
        "detector": ["--set", f"map={MAP}"],
        "estimator": ["--set", f"map={MAP}", "--set", f"vehicle_model={VEHICLE}"],
        "px4bridge": ["--set", f"connection=udpin:127.0.0.1:{bridge_port}"],
        "recorder": ["--out", str(out / "rec.mcap"), "--exclude", "**/image"],
        "viz": ["--rrd", str(out / "viz.rrd"), "--map", MAP, "--set", "rrd_segment_s=2"],
    }[name]


SERVICES = ("sim", "px4bridge", "recorder", "camera", "detector", "estimator")


class Stack:
    """The services of one test under apps.up's Supervisor (as ``tagvio up`` runs them), by name.

    Nothing restarts by itself (restart: never): a test kills and restarts on purpose.
    """

    def __init__(self, procs: Procs, out: Path, names: tuple[str, ...] = SERVICES) -> None:
        self.out = out
        self.bridge_port, self.sim_port = free_udp_port(), free_udp_port()
        self.relay = Relay(self.sim_port, self.bridge_port)
        (out / "logs").mkdir(exist_ok=True)
        specs = tuple(
            ServiceSpec(
                name=n,
                service=n,
                args=tuple(service_args(n, self.bridge_port, self.sim_port, self.relay.port, out)),
                vehicle=None,
                restart="never",
            )
            for n in names
        )
        stack = UpStack.of("robustness live stack", specs)
        self._started: dict[str, float] = {}
        self._up_log = open(out / "logs" / "up.log", "a")  # noqa: SIM115 - closed in stop()
        self.sup = Supervisor(
            stack, out=self._up_log, env=procs.env, log_dir=out / "logs", on_start=self._on_start, color=False
        )
        self.names = list(names)
        self._thread = threading.Thread(target=self.sup.run, kwargs={"install_signals": False}, daemon=True)

    def _on_start(self, name: str) -> None:
        self._started[name] = time.monotonic()

    def run(self) -> None:
        """Start the supervisor (every service at once)."""
        self._thread.start()

    def start(self, name: str) -> float:
        """Restart a killed service; returns the monotonic time of its Popen."""
        before = self._started.get(name, 0.0)
        self.sup.restart(name)
        deadline = time.monotonic() + 10.0
        while self._started.get(name, 0.0) == before and time.monotonic() < deadline:
            time.sleep(0.005)
        assert self._started.get(name, 0.0) != before, f"{name} was not restarted"
        return self._started[name]

    def kill9(self, name: str) -> float:
        """SIGKILL; returns the time of the kill."""
        t = time.monotonic()
        self.sup.kill(name, signal.SIGKILL)
        return t

    def alive(self) -> list[str]:
        """Names of the services still running."""
        return [c.spec.name for c in self.sup.children if c.proc is not None and c.proc.poll() is None]

    def stop(self) -> None:
        """Stop every service (SIGINT, then SIGKILL after their stop timeout)."""
        self.sup.request_stop("test over")
        self._thread.join(30.0)
        self._up_log.close()


OUTPUT_KEY = {
    "camera": keys.camera_info(),  # 1 Hz, so "first output" is up to 1 s late for the camera
    "detector": keys.detections(),
    "estimator": keys.vo(),
}


class Observer:
    """A Bus in the test: arrival times of the outputs, the latest Health of each service."""

    def __init__(self) -> None:
        self.bus = Bus("robustness-observer")
        self.first: dict[str, list[float]] = {k: [] for k in OUTPUT_KEY}
        self.health: dict[str, dict[str, Any]] = {}
        self.health_at: dict[str, float] = {}
        for name, key in OUTPUT_KEY.items():
            self.bus.session.declare_subscriber(
                key, lambda _s, n=name: self.first[n].append(time.monotonic())
            )
        self.bus.subscribe(keys.health(), self._on_health, expect="tagvio.Health/1")

    def _on_health(self, msg: dict[str, Any], key: str) -> None:
        self.health[key.rsplit("/", 1)[-1]] = msg
        self.health_at[key.rsplit("/", 1)[-1]] = time.monotonic()

    def fresh_health(self, service: str, timeout: float = 3.0) -> tuple[float, dict[str, int]]:
        """(arrival, counters) of the next Health of ``service``."""
        t = time.monotonic()
        deadline = t + timeout
        while self.health_at.get(service, 0.0) <= t and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.health_at.get(service, 0.0) > t, f"no Health of {service}"
        return self.health_at[service], dict(self.health[service].get("counters", {}))

    def output_after(self, name: str, t: float, timeout: float) -> float | None:
        """Arrival of the first output of ``name`` after t."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = [x for x in list(self.first[name]) if x > t]
            if got:
                return got[0]
            time.sleep(0.01)
        return None

    def bad_input(self, service: str) -> int:
        """bad_input counter of the service's latest Health."""
        return int(self.health.get(service, {}).get("counters", {}).get("bad_input", 0))


def fault(stack: Stack, obs: Observer, name: str, outage_s: float = 1.0) -> dict[str, Any]:
    """kill -9 ``name``, wait, restart; measure what the relay and the observer saw."""
    r = stack.relay
    t_kill = stack.kill9(name)
    time.sleep(outage_s)
    others = [n for n in stack.names if n != name]
    still = stack.alive()
    assert all(n in still for n in others), f"{set(others) - set(still)} died when {name} was killed"
    during = r.odometry_since(t_kill + 0.3)  # poses in flight at the kill are < max_age_s 0.25 s old
    sim_var = [m.pose_covariance[0] for _, m in list(r.from_sim)]  # the autopilot's own x variance
    var_kill = [m.pose_covariance[0] for t, m in list(r.from_sim) if t <= t_kill]
    t_start = stack.start(name)
    t_first = r.wait_odometry(t_start, 25.0)
    assert t_first is not None, f"no ODOMETRY within 25 s of restarting {name}"
    t_out = obs.output_after(name, t_start, 0.1) if name in OUTPUT_KEY else t_first
    t_fused = r.wait_fused(t_first - 0.05, 10.0)
    last_before = max((t for t, _ in list(r.to_sim) if t <= t_kill + 0.3), default=t_kill)
    res = {
        "fault": f"kill -9 {name}",
        "odometry_during_outage": len(during),
        "last_odometry_after_kill_ms": round((last_before - t_kill) * 1e3),
        "restart_to_service_output_s": round((t_out or math.nan) - t_start, 2),
        "restart_to_first_odometry_s": round(t_first - t_start, 2),
        "service_output_to_odometry_s": round(t_first - (t_out or math.nan), 3),
        "restart_to_fused_s": round((t_fused or math.nan) - t_start, 2),
        "sim_x_sigma_m_at_kill_and_restart": (
            round(math.sqrt(var_kill[-1]), 4) if var_kill else None,
            round(math.sqrt(sim_var[-1]), 4) if sim_var else None,
        ),
    }
    return res


def up(procs: Procs, tmp_path: Path, extra: tuple[str, ...] = ()) -> tuple[Stack, Observer]:
    st = Stack(procs, tmp_path, (*SERVICES, *extra))
    st.relay.__enter__()
    st.run()
    obs = Observer()
    assert st.relay.wait_odometry(0.0, 30.0) is not None, (
        f"the stack never produced ODOMETRY (logs: {tmp_path})"
    )
    time.sleep(1.0)
    return st, obs


def down(st: Stack, obs: Observer) -> None:
    obs.bus.close()
    st.relay.__exit__()
    st.stop()
