"""``tagvio run sim``: the simulated vehicle in real time, MAVLink over UDP, Truth on Zenoh.

A thin adapter around the pure cores: Autopilot (autopilot.py) stepped in fixed IMU ticks
locked to the wall clock, one MavlinkEndpoint (mavlink_endpoint.py) per UDP link, and a
Truth publisher. Lockstep experiments use the cores directly (see mavlink_endpoint.py).
"""

from __future__ import annotations

import argparse
import logging
import select
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from services.sim.autopilot import Autopilot, truth_message
from services.sim.config import Config
from services.sim.mavlink_endpoint import MavlinkEndpoint
from tagvio import keys
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides
from tagvio.errors import ConfigError
from tagvio.service import ServiceDef, service_main

log = logging.getLogger("tagvio.sim")
MAX_CATCHUP_TICKS = 25


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """``"127.0.0.1:14580"`` -> ("127.0.0.1", 14580); ConfigError naming ``what``."""
    host, sep, port = text.rpartition(":")
    try:
        if not sep or not host:
            raise ValueError
        return host, int(port)
    except ValueError as err:
        raise ConfigError(f"{what}: expected HOST:PORT, got {text!r}") from err


@dataclass
class UdpLink:
    """One MAVLink link: a bound socket, its endpoint core and where to send."""

    name: str
    endpoint: MavlinkEndpoint
    sock: socket.socket
    targets: list[tuple[str, int]] = field(default_factory=list)
    tx_errors: int = 0

    def drain(self) -> None:
        """Feed every waiting datagram to the endpoint; learn the partner's address."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # e.g. ICMP port unreachable reported on a later call
                log.debug("%s: recv: %s", self.name, err)
                return
            self.endpoint.receive(data)
            a = (str(addr[0]), int(addr[1]))
            if a not in self.targets:  # PX4 answers the address it hears from, too
                log.info("%s link: partner at %s:%d", self.name, *a)
                self.targets.append(a)

    def flush(self) -> None:
        """Send everything the endpoint has queued or due."""
        for data in self.endpoint.poll_outgoing():
            for t in self.targets:
                try:
                    self.sock.sendto(data, t)
                except OSError:
                    self.tx_errors += 1


def open_link(name: str, ap: Autopilot, cfg: Config, bind: str, remote: str) -> UdpLink:
    """Bind ``bind`` and send to ``remote`` (PX4 SITL style)."""
    host, port = parse_hostport(bind, f"{name}_bind")
    rhost, rport = parse_hostport(remote, f"{name}_remote")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        raise ConfigError(f"{name}_bind {bind}: cannot bind: {err.strerror}") from err
    sock.setblocking(False)
    return UdpLink(name, MavlinkEndpoint(ap, cfg, name=name), sock, [(rhost, rport)])


def _parser() -> argparse.ArgumentParser:
    """Command-line options of the service."""
    p = argparse.ArgumentParser(prog="tagvio run sim", description=__doc__)
    p.add_argument("--config", help="YAML config file (keys of services/sim/config.py)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="Zenoh vehicle namespace (default uav0)")
    p.add_argument("--airframe", help="vehicle preset or file (same as --set vehicle=...)")
    p.add_argument("--no-bus", action="store_true", help="MAVLink only: do not publish Truth on Zenoh")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run)")
    return p


@dataclass
class Setup:
    """The simulator with its MAVLink sockets bound (a port in use is a ConfigError, exit 2)."""

    cfg: Config
    ap: Autopilot
    links: list[UdpLink]
    vehicle: str
    no_bus: bool
    duration: float


def setup(a: argparse.Namespace) -> Setup:
    """Config, autopilot, the bound UDP links."""
    overrides = parse_overrides(a.set)
    if a.airframe:
        overrides["vehicle"] = a.airframe
    cfg = load_config(Config, a.config, overrides=overrides, env_prefix="TAGVIO_SIM_")
    ap = Autopilot(cfg, clock=WallClock())
    links = [open_link("mavlink", ap, cfg, cfg.mavlink_bind, cfg.mavlink_remote)]
    if cfg.gcs_bind:
        try:
            links.append(open_link("gcs", ap, cfg, cfg.gcs_bind, cfg.gcs_remote))
        except ConfigError:
            links[0].sock.close()
            raise
    return Setup(cfg, ap, links, a.vehicle, a.no_bus, a.duration)


class SimService:
    """The real-time simulator on a Bus (None: MAVLink only)."""

    def __init__(self, st: Setup, bus: Any) -> None:
        self.st = st
        self.bus = bus

    def run(self, stop: threading.Event) -> int:
        """Until ``stop`` (or ``--duration``)."""
        st = self.st
        run(st.ap, st.cfg, st.links, stop, self.bus, st.vehicle, st.duration)
        return 0

    def close(self) -> None:
        """Close the UDP sockets."""
        for link in self.st.links:
            link.sock.close()


SERVICE = ServiceDef("sim", _parser, setup, SimService, uses_bus=lambda st: not st.no_bus)


def main(argv: Sequence[str]) -> int:
    """Run the simulator in real time until SIGINT/SIGTERM (or --duration); 2 on a bad config."""
    return service_main(SERVICE, argv)


def run(
    ap: Autopilot,
    cfg: Config,
    links: list[UdpLink],
    stop: threading.Event,
    bus: Any,
    vehicle: str,
    duration: float,
) -> None:
    """The real-time loop: receive, step in IMU ticks to the wall clock, send, publish."""
    tick = 1.0 / cfg.imu_hz
    pub = bus.publisher(keys.truth(vehicle)) if bus is not None else None
    truth_period = 1.0 / cfg.truth_hz if cfg.truth_hz > 0 else 0.0
    next_truth = 0.0
    next_stats = 1.0
    reported: dict[str, int] = {}
    t0 = time.monotonic()
    # simulated time starts now: anchor the UNIX time of boot to this instant, so Truth
    # stamps (boot + t_sim) sit on the wall clock and not behind it by the start-up time
    ap.boot_unix_ns = time.time_ns() - ap.t_sim_ns
    log.info(
        "sim %s: MAVLink %s",
        cfg.vehicle,
        ", ".join(f"{lk.name} {lk.sock.getsockname()} -> {lk.targets}" for lk in links),
    )
    if bus is not None:
        bus.stats.set_state("ok")
    while not stop.is_set():
        elapsed = time.monotonic() - t0
        if duration and elapsed >= duration:
            break
        for lk in links:
            lk.drain()
        n = 0
        while ap.time_s() + tick <= elapsed:
            ap.step(tick)
            n += 1
            if n >= MAX_CATCHUP_TICKS:  # cannot keep up: drop time rather than spiral
                # the simulated world pauses for the dropped time; moving the UNIX time of
                # boot keeps Truth stamps (boot + t_sim) on the wall clock the camera uses
                behind = elapsed - ap.time_s()
                t0 += behind
                ap.boot_unix_ns += round(behind * 1e9)
                if bus is not None:
                    bus.stats.count("overruns")
                break
        for lk in links:
            lk.flush()
        if pub is not None and truth_period and ap.time_s() >= next_truth:
            next_truth = ap.time_s() + truth_period
            pub.put(truth_message(ap, pub.next_seq(), bus.source))
        if bus is not None and ap.time_s() >= next_stats:
            next_stats = ap.time_s() + 1.0
            totals = {f"{lk.name}.{k}": v for lk in links for k, v in lk.endpoint.counters.items()}
            totals.update(ap.ekf.counters.totals())
            for key, v in totals.items():
                if v > reported.get(key, 0):
                    bus.stats.count(key, v - reported.get(key, 0))
                    reported[key] = v
            bus.stats.set_state("degraded" if ap.failsafe else "ok", ap.failsafe or "")
        wait = max(0.0, (ap.time_s() + tick) - (time.monotonic() - t0))
        select.select([lk.sock for lk in links], [], [], min(wait, tick))
