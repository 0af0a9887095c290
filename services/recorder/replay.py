"""``tagvio replay FILE``: republish an MCAP recording on its keys.

With ``--rate 1`` (default) messages go out with their original spacing (log times), with
``--rate 0`` as fast as possible (in order). ``--exclude 'tagvio/*/vo/**'`` leaves one
service's outputs out, so that another instance of it (say an estimator with other
settings) can run on identical inputs. The latest CameraInfo of each camera is also served
as a queryable on its key, as the camera service does.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence

from services.recorder.mcapio import Record, iter_recording

log = logging.getLogger("tagvio.replay")


def paced(
    records: Iterator[Record],
    rate: float,
    *,
    sleep: Callable[[float], bool],
    monotonic: Callable[[], float] = time.monotonic,
) -> Iterator[Record]:
    """Yield records at ``rate`` x their recorded spacing (0: no waiting); stops when sleep says so.

    ``sleep(dt)`` returns True to abort (a stop event's ``wait``).
    """
    t0_wall: float | None = None
    t0_log = 0
    for rec in records:
        if rate > 0:
            if t0_wall is None:
                t0_wall, t0_log = monotonic(), rec.log_time_ns
            due = t0_wall + (rec.log_time_ns - t0_log) / 1e9 / rate
            delay = due - monotonic()
            if delay > 0 and sleep(delay):
                return
        yield rec


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options of ``tagvio replay``."""
    ap = argparse.ArgumentParser(prog="tagvio replay", description=__doc__)
    ap.add_argument("file", help="an MCAP recording (a truncated one is read up to its last whole chunk)")
    ap.add_argument("--rate", type=float, default=1.0, help="speed factor; 0 = as fast as possible")
    ap.add_argument("--include", action="append", help="key expression to replay (default tagvio/**)")
    ap.add_argument("--exclude", action="append", default=[], help="key expression to leave out")
    ap.add_argument("--start-delay", type=float, default=0.5, help="s to wait for subscribers first")
    return ap.parse_args(list(argv))


def main(argv: Sequence[str]) -> int:
    """Replay the file once; exit 0 at its end (or on SIGINT/SIGTERM), 1 if it cannot be read."""
    from tagvio.bus import Bus, KeyFilter

    a = parse_args(argv)
    if a.rate < 0:
        log.error("--rate must be >= 0")
        return 2
    flt = KeyFilter(tuple(a.include or ("tagvio/**",)), tuple(a.exclude))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        records = iter_recording(a.file, flt)
        first = next(records, None)
    except OSError as err:
        log.error("%s: cannot read: %s", a.file, err)
        return 1

    def chained() -> Iterator[Record]:
        if first is not None:
            yield first
        yield from records

    n = 0
    with Bus("replay") as bus:
        pubs = {}
        latched: dict[str, bytes] = {}
        served: set[str] = set()
        if stop.wait(a.start_delay):
            return 0
        t_start = time.monotonic()
        for rec in paced(chained(), a.rate, sleep=stop.wait):
            if stop.is_set():
                break
            pub = pubs.get(rec.key)
            if pub is None:
                pub = pubs[rec.key] = bus.publisher(rec.key, heavy=rec.key.endswith("/image"))
            if rec.schema == "tagvio.CameraInfo/1":
                latched[rec.key] = rec.data
                if rec.key not in served:
                    served.add(rec.key)
                    bus.serve(rec.key, lambda k=rec.key: latched.get(k))
            pub.put_bytes(rec.data)
            n += 1
        log.info("replayed %d messages of %s in %.1f s", n, a.file, time.monotonic() - t_start)
    return 0
