"""``tagvio run offboard``: publish the trajectory's Setpoints at ``rate_hz`` on keys.setpoint(v)."""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

from services.offboard.config import Config
from services.offboard.core import OffboardCore
from tagvio import keys
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides
from tagvio.service import ServiceDef, service_main
from tagvio.trajectory import Trajectory, load_trajectory

log = logging.getLogger("tagvio.offboard")


def _parser() -> argparse.ArgumentParser:
    """Command-line options of the service."""
    ap = argparse.ArgumentParser(prog="tagvio run offboard", description=__doc__)
    ap.add_argument("--config", help="YAML config file (keys of services/offboard/config.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE)
    ap.add_argument("--trajectory", help="seed trajectoryParameters.yaml (same as --set trajectory=...)")
    return ap


def setup(a: argparse.Namespace) -> tuple[Config, Trajectory]:
    """Config and trajectory (a bad file is a ConfigError naming it, exit 2)."""
    overrides = parse_overrides(a.set)
    if a.trajectory:
        overrides["trajectory"] = a.trajectory
    cfg = load_config(Config, a.config, overrides=overrides, env_prefix="TAGVIO_OFFBOARD_")
    return cfg, Trajectory(load_trajectory(cfg.trajectory))


class OffboardService:
    """Setpoints of the trajectory at ``rate_hz`` on keys.setpoint(v)."""

    def __init__(self, st: tuple[Config, Trajectory], bus: Any) -> None:
        self.cfg, self.traj = st
        self.bus = bus
        self.pub = bus.publisher(keys.setpoint(bus.vehicle))
        self.core = OffboardCore(
            self.traj, WallClock(), source=bus.source, arm=self.cfg.arm, arm_at_s=self.cfg.arm_at_s
        )

    def run(self, stop: threading.Event) -> int:
        """Until ``stop``, or done (``exit_when_done``: exit 0 after ``done_hold_s``)."""
        cfg, traj, bus = self.cfg, self.traj, self.bus
        if cfg.start_delay_s > 0 and stop.wait(cfg.start_delay_s):
            return 0
        log.info(
            "flying %s (%.1f s) at %.0f Hz, arm=%s", traj.params.name, traj.duration, cfg.rate_hz, cfg.arm
        )
        bus.stats.set_state("ok")
        period = 1.0 / cfg.rate_hz
        next_t = time.monotonic()
        done_since: float | None = None
        while not stop.is_set():
            self.pub.put(self.core.tick())
            if self.core.done:
                done_since = done_since if done_since is not None else time.monotonic()
                if cfg.exit_when_done and time.monotonic() - done_since >= cfg.done_hold_s:
                    log.info("trajectory done")
                    break
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (suspended): resynchronise instead of bursting
                bus.stats.count("late_ticks")
                next_t = time.monotonic()
            elif delay > 0:
                stop.wait(delay)
        return 0

    def close(self) -> None:
        """Nothing to free."""


SERVICE = ServiceDef("offboard", _parser, setup, OffboardService)


def main(argv: Sequence[str]) -> int:
    """Run until the trajectory is done (with exit_when_done) or SIGINT/SIGTERM; 2 on a bad config."""
    return service_main(SERVICE, argv)
