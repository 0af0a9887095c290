"""``tagvio run offboard``: publish the trajectory's Setpoints at ``rate_hz`` on keys.setpoint(v)."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections.abc import Sequence

from services.offboard.config import Config
from services.offboard.core import OffboardCore
from tagvio import keys
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides
from tagvio.trajectory import Trajectory, load_trajectory

log = logging.getLogger("tagvio.offboard")


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options of the service."""
    ap = argparse.ArgumentParser(prog="tagvio run offboard", description=__doc__)
    ap.add_argument("--config", help="YAML config file (keys of services/offboard/config.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE)
    ap.add_argument("--trajectory", help="seed trajectoryParameters.yaml (same as --set trajectory=...)")
    return ap.parse_args(list(argv))


def main(argv: Sequence[str]) -> int:
    """Run until the trajectory is done (with exit_when_done) or SIGINT/SIGTERM."""
    from tagvio.bus import Bus

    a = parse_args(argv)
    overrides = parse_overrides(a.set)
    if a.trajectory:
        overrides["trajectory"] = a.trajectory
    cfg = load_config(Config, a.config, overrides=overrides, env_prefix="TAGVIO_OFFBOARD_")
    traj = Trajectory(load_trajectory(cfg.trajectory))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    clock = WallClock()
    with Bus("offboard", vehicle=a.vehicle) as bus:
        pub = bus.publisher(keys.setpoint(a.vehicle))
        bus.start_health()
        core = OffboardCore(traj, clock, source=bus.source, arm=cfg.arm, arm_at_s=cfg.arm_at_s)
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
            msg = core.tick()
            pub.put(msg)
            if core.done:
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
