"""``tagvio run recorder``: record tagvio keys into an MCAP file (one channel per key)."""

from __future__ import annotations

import argparse
import logging
import queue
import signal
import threading
import time
from collections.abc import Sequence

from services.recorder.config import Config
from services.recorder.mcapio import McapRecorder
from tagvio import keys
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides

log = logging.getLogger("tagvio.recorder")


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options of the service."""
    ap = argparse.ArgumentParser(prog="tagvio run recorder", description=__doc__)
    ap.add_argument("--config", help="YAML config file (keys of services/recorder/config.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="(the default include is every vehicle)")
    ap.add_argument("--out", help="MCAP file (same as --set out=...)")
    ap.add_argument("--include", action="append", help="key expression to record (repeatable)")
    ap.add_argument("--exclude", action="append", help="key expression not to record (repeatable)")
    return ap.parse_args(list(argv))


def main(argv: Sequence[str]) -> int:
    """Record until SIGINT/SIGTERM (or duration_s), then write the MCAP summary and exit 0."""
    import zenoh

    from tagvio.bus import Bus, KeyFilter

    a = parse_args(argv)
    ov = parse_overrides(a.set)
    if a.out:
        ov["out"] = a.out
    if a.include:
        ov["include"] = a.include
    if a.exclude:
        ov["exclude"] = a.exclude
    cfg = load_config(Config, a.config, overrides=ov, env_prefix="TAGVIO_RECORDER_")
    flt = KeyFilter(cfg.include, cfg.exclude)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    clock = WallClock()
    q: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=cfg.max_queue)
    with Bus("recorder", vehicle=a.vehicle) as bus:
        stats = bus.stats

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if not flt(key):
                return
            try:
                q.put_nowait((key, sample.payload.to_bytes(), clock.now_ns()))
                stats.tick("in")
            except queue.Full:
                stats.count("dropped")

        subs = [bus.session.declare_subscriber(expr, on_sample) for expr in cfg.include]
        bus.start_health()
        rec = McapRecorder(
            cfg.out,
            clock=clock,
            chunk_size=cfg.chunk_size,
            compression=cfg.compression,
            flush_s=cfg.flush_s,
            metadata={"include": ",".join(cfg.include), "exclude": ",".join(cfg.exclude)},
        )
        stats.set_state("ok")
        log.info("recording %s (minus %s) into %s", cfg.include, cfg.exclude or "nothing", cfg.out)
        t_end = time.monotonic() + cfg.duration_s if cfg.duration_s > 0 else None
        try:
            while not stop.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    break
                try:
                    key, payload, t = q.get(timeout=0.1)
                except queue.Empty:
                    rec.maybe_flush()
                    continue
                rec.write(key, payload, log_time_ns=t)
                stats.count("recorded")
        finally:
            while True:
                try:
                    key, payload, t = q.get_nowait()
                except queue.Empty:
                    break
                rec.write(key, payload, log_time_ns=t)
            for sub in subs:
                sub.undeclare()
            rec.close()
            log.info("wrote %d messages to %s", rec.count, cfg.out)
    return 0
