"""PX4's MAVLink time synchronisation (src/lib/timesync), as a pure class.

TIMESYNC (#111) carries nanoseconds. Rules (PX4 MavlinkTimesync::handle_message):
- a request has tc1 == 0: answer with tc1 = our time (ns), ts1 = the request's ts1;
- a reply has tc1 > 0 and ts1 = the time we sent our request: it gives one offset sample
  offset_us = (ts1/1000 + now_us - 2 * tc1/1000) / 2 (local minus remote, RTT assumed
  symmetric), used only if the round trip was shorter than MAX_RTT_SAMPLE (10 ms);
- the offset is smoothed by a double exponential filter whose gains go from 0.05 to 0.003
  over the first CONVERGENCE_WINDOW (500) samples; converged = 500 samples taken;
- once converged, 5 consecutive samples more than 100 ms off the estimate reset the filter
  (a clock jump on the other side);
- sync_stamp(remote_us) = remote_us + offset once converged, else the arrival time: this is
  why an unsynchronised companion's stamps count for nothing.
"""

from __future__ import annotations

import math

ALPHA_GAIN_INITIAL = 0.05
BETA_GAIN_INITIAL = 0.05
ALPHA_GAIN_FINAL = 0.003
BETA_GAIN_FINAL = 0.003
MAX_DEVIATION_SAMPLE_US = 100_000
MAX_CONSECUTIVE_HIGH_DEVIATION = 5


class Timesync:
    """Offset estimate between this (autopilot) clock and one remote clock."""

    def __init__(self, convergence_window: int = 500, max_rtt_us: int = 10_000) -> None:
        self.window = convergence_window
        self.max_rtt_us = max_rtt_us
        self.reset()
        self.samples_rejected_rtt = 0
        self.resets = 0

    def reset(self) -> None:
        """Full reset of the filter (PX4 reset_filter)."""
        self.sequence = 0
        self.offset_us = 0.0
        self.skew = 0.0
        self.alpha = ALPHA_GAIN_INITIAL
        self.beta = BETA_GAIN_INITIAL
        self.high_dev = 0
        self.last_rtt_us: int | None = None

    def converged(self) -> bool:
        """Enough samples taken (PX4 sync_converged)."""
        return self.sequence >= self.window

    def update(self, now_us: int, remote_ns: int, originate_ns: int) -> None:
        """One reply to our request: tc1 = remote_ns, ts1 = originate_ns (our send time)."""
        if remote_ns <= 0:
            return
        offset = (originate_ns // 1000 + now_us - (remote_ns // 1000) * 2) // 2
        rtt = now_us - originate_ns // 1000
        self.last_rtt_us = rtt
        if rtt < 0 or rtt >= self.max_rtt_us:
            self.samples_rejected_rtt += 1
            return
        deviation = abs(self.offset_us - offset)
        if self.converged() and deviation > MAX_DEVIATION_SAMPLE_US:
            self.high_dev += 1
            if self.high_dev > MAX_CONSECUTIVE_HIGH_DEVIATION:
                self.reset()
                self.resets += 1
            return
        if not self.converged():
            progress = self.sequence / self.window
            p = 1.0 - math.exp(0.5 * (1.0 - 1.0 / (1.0 - progress)))
            self.alpha = p * ALPHA_GAIN_FINAL + (1.0 - p) * ALPHA_GAIN_INITIAL
            self.beta = p * BETA_GAIN_FINAL + (1.0 - p) * BETA_GAIN_INITIAL
        else:
            self.alpha, self.beta = ALPHA_GAIN_FINAL, BETA_GAIN_FINAL
        prev = self.offset_us
        if self.sequence == 0:
            self.offset_us = float(offset)
        else:
            self.offset_us = self.alpha * offset + (1.0 - self.alpha) * (self.offset_us + self.skew)
            self.skew = self.beta * (self.offset_us - prev) + (1.0 - self.beta) * self.skew
        self.sequence += 1
        self.high_dev = 0

    def sync_stamp(self, remote_us: int, now_us: int) -> int:
        """A remote stamp in our clock once converged, else the arrival time now_us."""
        if self.converged():
            return int(remote_us + self.offset_us)
        return now_us
