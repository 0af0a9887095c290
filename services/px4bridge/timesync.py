"""MAVLink TIMESYNC (#111) offset estimation: a pure, clock-free estimator.

Protocol (MAVLink common.xml, as PX4 implements it in ``mavlink_timesync.cpp``): a request
carries ``tc1 = 0`` and ``ts1 = the sender's clock, ns``; the receiver answers with
``tc1 = its own clock, ns`` and ``ts1`` copied. Write theta = remote clock - local clock,
d_up / d_down the two one-way delays, and t3 the local arrival time of the answer:

    tc1 = ts1 + d_up + theta,      t3 = ts1 + d_up + d_down

so every answered request bounds theta from both sides (delays are never negative):

    tc1 - t3  <=  theta - d_down_min ... i.e.   L = tc1 - t3 <= theta <= tc1 - ts1 = U

PX4 (and MAVROS) use the classic per-sample estimate (L + U) / 2 = tc1 - (ts1 + t3) / 2,
whose error is half the asymmetry (d_up - d_down) / 2 of that one round trip, and smooth
it (PX4 keeps only samples with RTT < 10 ms). On a jittery link (20 ms of jitter: a radio,
a loaded companion computer) that error is several ms. Here the bounds are intersected over
a window of samples instead: theta is in [max L, min U], whose midpoint is off by only
(min d_up - min d_down) / 2, i.e. by the difference of the FASTEST forward and the FASTEST
backward trip seen in the window (taken from different round trips), and the half-width
(min U - max L) / 2 is a guaranteed error bound as long as the delays are symmetric at
their minimum (reported in Health as the uncertainty). This is the one-way minimum filter
of network clock synchronisation (Paxson 1998; the convex-hull methods of Moon, Skelly and
Towsley 1999 add a skew fit). A window of 10 s keeps clock drift small
(20 ppm x 10 s = 0.2 ms).

Each bound is loosened by ``tolerance_ns`` (default 5 ms) before intersecting. That leaves the
midpoint exactly where it was (both decisive bounds move by the same amount in opposite
directions) but absorbs a remote clock that is not continuous: one stepped in ticks and read
late, like a real-time simulator on a loaded machine, whose answers can be stamped a few ms
before the instant they were sent. If the bounds still cross (max L > min U: the relative skew of the clocks moved the offset by more
than the delay slack within the window, or a small step), the oldest samples are dropped until
the rest agree (counted: ``crossed``), so the window adapts to the drift; 5 consecutive
samples far (> jump_ns) from the estimate restart the window (autopilot reboot, NTP step),
like PX4's MAX_CONSECUTIVE_HIGH_DEVIATION. Without a skew estimate the error grows by about
skew x (age of the decisive samples) / 2: measured 0.1 ms at 20 ppm and 0.5 ms at 100 ppm
with a 10 s window (tests/services/px4bridge, lockstep).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

JUMP_CONSECUTIVE = 5


@dataclass(frozen=True)
class TimesyncSample:
    """One completed round trip (all in ns): the bounds lo <= theta <= hi."""

    t_local_ns: int
    rtt_ns: int
    lo_ns: int
    hi_ns: int


class TimesyncEstimator:
    """Window of round-trip samples -> offset theta = remote - local, in ns."""

    def __init__(
        self,
        *,
        window: int = 100,
        min_samples: int = 10,
        max_rtt_ns: int = 200_000_000,
        jump_ns: int = 50_000_000,
        tolerance_ns: int = 5_000_000,
    ) -> None:
        self.window = window
        self.tolerance_ns = tolerance_ns
        self.min_samples = min_samples
        self.max_rtt_ns = max_rtt_ns
        self.jump_ns = jump_ns
        self._samples: deque[TimesyncSample] = deque(maxlen=window)
        self._offset_ns: int | None = None
        self._halfwidth_ns: float | None = None
        self._best_rtt_ns: int | None = None
        self._high_deviation = 0
        self._converged = False
        self.rejected_rtt = 0
        self.crossed = 0
        self.resets = 0

    def reset(self) -> None:
        """Forget every sample (link lost, clock jump)."""
        self._samples.clear()
        self._offset_ns = None
        self._halfwidth_ns = None
        self._best_rtt_ns = None
        self._high_deviation = 0
        self._converged = False

    @property
    def converged(self) -> bool:
        """True once ``min_samples`` good samples have been in the window since the last reset.

        Dropping the oldest samples because their bounds crossed newer ones (drift, a remote
        clock read late) does not undo it: the samples left still pin the offset. Measured in
        the live demo (a real-time sim on 2 cores): the window shrank below min_samples a dozen
        times a minute, and each time the bridge held poses as unsynced (57 of 1511).
        """
        return self._converged and self._offset_ns is not None

    @property
    def jump_suspected(self) -> bool:
        """True while high-deviation samples are pending: the offset may have just stepped.

        Between the first such sample and the JUMP_CONSECUTIVE-th (which restarts the window)
        or the next normal one (an outlier after all), the estimate cannot be trusted.
        """
        return self._high_deviation > 0

    @property
    def offset_ns(self) -> int | None:
        """Current estimate of remote - local (ns), or None before the first sample."""
        return self._offset_ns

    @property
    def uncertainty_ns(self) -> float | None:
        """Half-width of the feasible offset interval (ns), the error bound for symmetric minima."""
        return self._halfwidth_ns

    @property
    def best_rtt_ns(self) -> int | None:
        """Smallest RTT in the window (ns)."""
        return self._best_rtt_ns

    @property
    def n_samples(self) -> int:
        """Samples in the window."""
        return len(self._samples)

    def add(self, ts1_local_ns: int, tc1_remote_ns: int, t3_local_ns: int) -> bool:
        """Add one answered request; returns False when the sample was rejected.

        Args:
            ts1_local_ns: our clock when the request left (echoed back in ts1).
            tc1_remote_ns: the remote clock when it answered.
            t3_local_ns: our clock when the answer arrived.
        """
        rtt = t3_local_ns - ts1_local_ns
        if rtt < 0 or rtt > self.max_rtt_ns:
            self.rejected_rtt += 1
            return False
        sample = TimesyncSample(t3_local_ns, rtt, tc1_remote_ns - t3_local_ns, tc1_remote_ns - ts1_local_ns)
        if self.converged and self._offset_ns is not None:
            mid = (sample.lo_ns + sample.hi_ns) // 2
            if abs(mid - self._offset_ns) > self.jump_ns + rtt / 2:
                self._high_deviation += 1
                if self._high_deviation < JUMP_CONSECUTIVE:
                    return False
                self.resets += 1
                self.reset()
            else:
                self._high_deviation = 0
        self._samples.append(sample)
        self._update()
        self._converged = self._converged or len(self._samples) >= self.min_samples
        return True

    def _update(self) -> None:
        tol = self.tolerance_ns
        lo = max(s.lo_ns for s in self._samples) - tol
        hi = min(s.hi_ns for s in self._samples) + tol
        if lo > hi:
            # Inconsistent bounds: the clocks drifted apart by more than the delay slack over
            # the window (relative skew), or one of them stepped. Drop the oldest samples until
            # the rest agree: the window shortens to what the drift allows.
            self.crossed += 1
            while lo > hi and len(self._samples) > 1:
                self._samples.popleft()
                lo = max(s.lo_ns for s in self._samples) - tol
                hi = min(s.hi_ns for s in self._samples) + tol
        self._best_rtt_ns = min(s.rtt_ns for s in self._samples)
        self._offset_ns = (lo + hi) // 2  # integer ns: offsets reach 1.7e18 (UNIX vs boot time)
        self._halfwidth_ns = (hi - lo) / 2.0 - tol

    def to_remote(self, local_ns: int) -> int | None:
        """A local time in the remote clock, or None before the first sample."""
        if self._offset_ns is None:
            return None
        return local_ns + round(self._offset_ns)  # int + int: no float rounding at 1e18 ns

    def to_local(self, remote_ns: int) -> int | None:
        """A remote time in the local clock, or None before the first sample."""
        if self._offset_ns is None:
            return None
        return remote_ns - round(self._offset_ns)
