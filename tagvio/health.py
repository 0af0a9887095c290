"""Health bookkeeping of a service: counters, rates and latency percentiles, as a message.

Pure and thread-safe: the bus adapter publishes ``snapshot()`` once per second. Latency
samples live in a bounded ring, so memory does not grow with uptime.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np

from tagvio.wire import header

WINDOW_S = 5.0
_RING = 2048


class HealthStats:
    """Counters, event rates (over the last WINDOW_S seconds) and latency rings."""

    def __init__(self, service: str, source: str | None = None) -> None:
        self.service = service
        self.source = source or service
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._counters: dict[str, int] = {}
        self._events: dict[str, deque[float]] = {}
        self._lat: dict[str, deque[float]] = {}
        self._seq = 0
        self.state = "starting"
        self.message = ""

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to a counter (bad_input, dropped, unknown_ids, ...)."""
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + n

    def counter(self, name: str) -> int:
        """Current value of a counter (0 if never counted)."""
        with self._lock:
            return self._counters.get(name, 0)

    def tick(self, name: str) -> None:
        """Record one event of a stream whose rate is reported (``in``, ``out``)."""
        now = time.monotonic()
        with self._lock:
            q = self._events.setdefault(name, deque(maxlen=_RING))
            q.append(now)

    def observe_ms(self, name: str, value_ms: float) -> None:
        """Record one latency sample in milliseconds.

        A negative or non-finite sample (a stamp from the future: clocks of two hosts
        disagree) is counted as ``<name>.invalid`` instead: it must not make the Health
        message itself invalid, which every receiver would drop.
        """
        v = float(value_ms)
        with self._lock:
            if not (v >= 0.0 and v < float("inf")):
                key = f"{name}.invalid"
                self._counters[key] = self._counters.get(key, 0) + 1
                return
            self._lat.setdefault(name, deque(maxlen=_RING)).append(v)

    def set_state(self, state: str, message: str = "") -> None:
        """Set the reported state (starting, ok, degraded, failed, stopped) and a reason."""
        with self._lock:
            self.state = state
            self.message = message

    def snapshot(self, stamp_ns: int | None = None) -> dict[str, Any]:
        """A Health message of the current state."""
        now = time.monotonic()
        with self._lock:
            rates = {}
            for name, q in self._events.items():
                recent = [t for t in q if now - t <= WINDOW_S]
                span = min(WINDOW_S, now - self._t0)
                rates[name] = round(len(recent) / span, 3) if span > 0 else 0.0
            lat = {}
            for name, ring in self._lat.items():
                if ring:
                    a = np.fromiter(ring, dtype=np.float64)
                    lat[name] = {
                        "p50": float(np.percentile(a, 50)),
                        "p99": float(np.percentile(a, 99)),
                        "max": float(a.max()),
                        "n": len(a),
                    }
            self._seq += 1
            msg = header(
                "tagvio.Health/1", stamp_ns=stamp_ns or time.time_ns(), seq=self._seq, source=self.source
            )
            msg.update(
                service=self.service,
                state=self.state,
                uptime_s=round(now - self._t0, 3),
                rates_hz=rates,
                latency_ms=lat,
                counters=dict(self._counters),
            )
            if self.message:
                msg["message"] = self.message[:512]
            return msg
