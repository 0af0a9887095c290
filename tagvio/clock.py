"""Clocks: wall time for live services, a settable simulated clock for lockstep runs.

Cores never read time themselves; they take a Clock so the same code runs live and in
lockstep (deterministic, faster than real time).
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """What cores may ask of time."""

    def now_ns(self) -> int:
        """Current time in ns since the UNIX epoch (stamps on the wire)."""
        ...

    def monotonic(self) -> float:
        """Seconds from an arbitrary origin, never going back (timeouts, rates)."""
        ...


class WallClock:
    """The host's clocks."""

    def now_ns(self) -> int:
        """time.time_ns()."""
        return time.time_ns()

    def monotonic(self) -> float:
        """time.monotonic()."""
        return time.monotonic()


class SimClock:
    """A clock that moves only when told to (lockstep); starts at ``start_ns``."""

    def __init__(self, start_ns: int = 1_700_000_000_000_000_000) -> None:
        self._t0 = start_ns
        self._ns = start_ns
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        """Simulated epoch time in ns."""
        with self._lock:
            return self._ns

    def monotonic(self) -> float:
        """Simulated seconds since the start."""
        with self._lock:
            return (self._ns - self._t0) / 1e9

    def advance(self, dt_s: float) -> int:
        """Move time forward by ``dt_s`` seconds; returns the new now_ns."""
        if dt_s < 0:
            raise ValueError("a simulated clock does not go back")
        with self._lock:
            self._ns += round(dt_s * 1e9)
            return self._ns

    def set_ns(self, t_ns: int) -> None:
        """Jump to ``t_ns`` (>= now)."""
        with self._lock:
            if t_ns < self._ns:
                raise ValueError("a simulated clock does not go back")
            self._ns = t_ns
