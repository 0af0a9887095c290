"""px4bridge service: a thin adapter around BridgeCore (see core.py and README.md).

``transport: zenoh`` builds zenohservice.ZenohService instead (PX4's own Zenoh topics).

Zenoh callbacks (VisionPose, Setpoint) and the MAVLink loop (receive as data arrives, tick
when the core's next timer is due: BridgeCore.next_due, every 10 ms while offboard setpoints
flow, at least every 100 ms) share the core under one lock; packets go out through a
pymavlink connection, which is reopened after an I/O error or a lost link (serial/TCP). SIGINT/SIGTERM exit cleanly (0);
a bad config or connection string exits 2 (tagvio/service.py).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence

from services.px4bridge.callbacks import BridgeCallbacks
from services.px4bridge.config import ENV_PREFIX, Config
from services.px4bridge.core import BridgeCore
from services.px4bridge.link import MavLink, parse_connection
from services.px4bridge.zenohservice import ZenohService
from tagvio import keys
from tagvio.bus import Bus
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides
from tagvio.errors import TagvioError
from tagvio.service import ServiceDef, service_main

log = logging.getLogger("tagvio.px4bridge")

TICK_S = 0.01
"""The shortest read between steps (the loop's step while setpoints flow or a timer is due)."""
IDLE_MAX_S = 0.1
"""The longest read between steps when no timer is due sooner (BridgeCore.next_due)."""


def read_timeout(due: float, now: float) -> float:
    """How long a step may read the link before it ticks: until ``due``, within [TICK_S, IDLE_MAX_S].

    Never 0: a timer already due (or a setpoint stream, whose next_due is now) gets the
    10 ms step the loop always had, not a read that returns at once and spins the loop.
    """
    return min(IDLE_MAX_S, max(TICK_S, due - now))


def parse_args_parser() -> argparse.ArgumentParser:
    """The command line of ``tagvio run px4bridge``."""
    ap = argparse.ArgumentParser(prog="tagvio run px4bridge", description="Zenoh <-> MAVLink bridge for PX4")
    ap.add_argument("--config", help="YAML config file (see services/px4bridge/README.md)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="vehicle namespace (default uav0)")
    ap.add_argument("--instance", default=None, help="instance name in Health (default px4bridge)")
    ap.add_argument("--connection", default=None, help="shortcut for --set connection=URL")
    return ap


def setup(args: argparse.Namespace) -> Config:
    """The bridge's config; the connection string is checked here (ConfigError, exit 2)."""
    overrides = parse_overrides(args.set)
    if args.connection:
        overrides["connection"] = args.connection
    cfg = load_config(Config, args.config, overrides=overrides, env_prefix=ENV_PREFIX)
    parse_connection(cfg.connection, cfg.baud)
    return cfg


class Service(BridgeCallbacks):
    """The running bridge: owns the MAVLink connection and the core, on one Bus.

    ``Service(cfg, bus)`` subscribes (the link opens at the first step, and reopens after a
    loss); ``run(stop)`` steps it (:meth:`step`); ``close()`` closes the link. (``link``: a
    MavLink of the caller's, for tests.)
    """

    def __init__(self, cfg: Config, bus: Bus, link: MavLink | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        if link is None:
            src_sys = cfg.source_system or cfg.target_system or 1
            endpoint = parse_connection(cfg.connection, cfg.baud)
            link = MavLink(endpoint, source_system=src_sys, source_component=cfg.source_component)
        self.link = link
        self.core = BridgeCore(cfg, WallClock(), stats=bus.stats, source=bus.source)
        self.lock = threading.Lock()
        self.pub = bus.publisher(keys.ekf_odometry(bus.vehicle))
        self._io_failed = False
        self._opened_at = -1e9
        self._was_up = False
        v = bus.vehicle
        self.subscribe_inputs(cfg.estimator_name)
        log.info(
            "px4bridge: %s <-> %s (vo/%s, offboard %s)",
            keys.root(v),
            cfg.connection,
            cfg.estimator_name,
            "ENABLED" if cfg.offboard else "off",
        )

    def run(self, stop: threading.Event) -> int:
        """Step until ``stop`` is set."""
        while not stop.is_set():
            self.step()
        return 0

    def close(self) -> None:
        """Close the MAVLink connection."""
        self.link.close()

    def send(self, packets: list[bytes]) -> None:
        """Write packets; an I/O error marks the link for reopening (counted)."""
        for p in packets:
            try:
                self.link.write(p)
            except OSError as err:
                self.bus.stats.count("link_io_error")
                if not self._io_failed:
                    log.warning("px4bridge: MAVLink write failed: %s", err)
                self._io_failed = True
                return

    def _ensure_link(self) -> None:
        now = time.monotonic()
        lost = self._was_up and not self.core.link_up and self.link.endpoint.kind != "udp"
        if (
            self._io_failed or lost or not self.link.is_open
        ) and now - self._opened_at >= self.cfg.reconnect_s:
            self._opened_at = now
            try:
                self.link.reopen()
                self._io_failed = False
                if lost:
                    self.bus.stats.count("link_reopened")
                    self._was_up = False
            except (OSError, TagvioError) as err:
                self.bus.stats.count("link_open_failed")
                self.link.close()
                log.warning("px4bridge: cannot open %s: %s (retrying)", self.link.endpoint.device, err)

    def step(self) -> None:
        """One loop iteration: read (until data or the core's next timer), feed the core, tick, publish."""
        self._ensure_link()
        with self.lock:
            now = self.core.clock.monotonic()
            wait = read_timeout(self.core.next_due(now), now)
        try:
            data = self.link.recv(wait) if self.link.is_open else b""
        except OSError as err:
            data = b""
            self.bus.stats.count("link_io_error")
            self._io_failed = True
            log.warning("px4bridge: MAVLink read failed: %s", err)
        if not self.link.is_open:
            time.sleep(TICK_S)
        with self.lock:
            msgs = self.core.receive(data, datagram=self.link.datagram) if data else []
            self.send(self.core.take_outgoing())
            self.send(self.core.tick())
            state, message = self.core.health_state()
            self.bus.stats.set_state(state, message)
            self._was_up = self._was_up or self.core.link_up
        self.publish(msgs)


def build(cfg: Config, bus: Bus) -> Service | ZenohService:
    """The bridge of the configured transport (``transport: mavlink|zenoh``)."""
    if cfg.transport == "zenoh":
        return ZenohService(cfg, bus)
    return Service(cfg, bus)


SERVICE = ServiceDef("px4bridge", parse_args_parser, setup, build)


def main(argv: Sequence[str]) -> int:
    """``tagvio run px4bridge``: run until SIGINT/SIGTERM; exit 0, 2 on a bad config or connection."""
    return service_main(SERVICE, argv)
