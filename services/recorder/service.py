"""``tagvio run recorder``: record tagvio keys into an MCAP file (one channel per key)."""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections.abc import Sequence
from typing import Any

from services.recorder.config import Config
from services.recorder.mcapio import McapRecorder
from tagvio import keys
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides
from tagvio.service import ServiceDef, service_main

log = logging.getLogger("tagvio.recorder")


def _parser() -> argparse.ArgumentParser:
    """Command-line options of the service."""
    ap = argparse.ArgumentParser(prog="tagvio run recorder", description=__doc__)
    ap.add_argument("--config", help="YAML config file (keys of services/recorder/config.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="(the default include is every vehicle)")
    ap.add_argument("--out", help="MCAP file (same as --set out=...)")
    ap.add_argument("--include", action="append", help="key expression to record (repeatable)")
    ap.add_argument("--exclude", action="append", help="key expression not to record (repeatable)")
    return ap


def setup(a: argparse.Namespace) -> Config:
    """The recorder's config."""
    ov = parse_overrides(a.set)
    if a.out:
        ov["out"] = a.out
    if a.include:
        ov["include"] = a.include
    if a.exclude:
        ov["exclude"] = a.exclude
    cfg = load_config(Config, a.config, overrides=ov, env_prefix="TAGVIO_RECORDER_")
    from tagvio.bus import KeyFilter

    KeyFilter(cfg.include, cfg.exclude)  # a bad key expression: ConfigError here, exit 2
    return cfg


class RecorderService:
    """Raw payloads of the included keys, queued by the Zenoh callbacks, written by ``run``.

    It records what Zenoh delivers, so in a group it needs ``delivery: zenoh`` (a direct
    hand-over never reaches Zenoh's subscribers in the process; apps/group.py refuses it).
    """

    def __init__(self, cfg: Config, bus: Any) -> None:
        import zenoh

        from tagvio.bus import KeyFilter

        self.cfg = cfg
        self.bus = bus
        self.clock = WallClock()
        self.flt = KeyFilter(cfg.include, cfg.exclude)
        self.q: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=cfg.max_queue)

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if not self.flt(key):
                return
            try:
                self.q.put_nowait((key, sample.payload.to_bytes(), self.clock.now_ns()))
                bus.stats.tick("in")
            except queue.Full:
                bus.stats.count("dropped")

        self.subs = [bus.session.declare_subscriber(expr, on_sample) for expr in cfg.include]
        self.rec = McapRecorder(
            cfg.out,
            clock=self.clock,
            chunk_size=cfg.chunk_size,
            compression=cfg.compression,
            flush_s=cfg.flush_s,
            metadata={"include": ",".join(cfg.include), "exclude": ",".join(cfg.exclude)},
        )

    def run(self, stop: threading.Event) -> int:
        """Write until ``stop`` (or ``duration_s``)."""
        cfg, rec = self.cfg, self.rec
        self.bus.stats.set_state("ok")
        log.info("recording %s (minus %s) into %s", cfg.include, cfg.exclude or "nothing", cfg.out)
        t_end = time.monotonic() + cfg.duration_s if cfg.duration_s > 0 else None
        while not stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            try:
                key, payload, t = self.q.get(timeout=0.1)
            except queue.Empty:
                rec.maybe_flush()
                continue
            rec.write(key, payload, log_time_ns=t)
            self.bus.stats.count("recorded")
        return 0

    def close(self) -> None:
        """Write what is still queued, then the MCAP summary."""
        for sub in self.subs:
            sub.undeclare()
        while True:
            try:
                key, payload, t = self.q.get_nowait()
            except queue.Empty:
                break
            self.rec.write(key, payload, log_time_ns=t)
        self.rec.close()
        log.info("wrote %d messages to %s", self.rec.count, self.cfg.out)


SERVICE = ServiceDef("recorder", _parser, setup, RecorderService, direct_ok=False)


def main(argv: Sequence[str]) -> int:
    """Record until SIGINT/SIGTERM (or duration_s), then write the MCAP summary and exit 0."""
    return service_main(SERVICE, argv)
