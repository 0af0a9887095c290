"""The thesis' weighted moving average (FIR, thesis eq. 21) over output poses, done safely.

Differences from the original code (ORIGINAL-CODE.md 6.11):
- quaternions are sign-aligned to the newest sample before the weighted Markley mean;
- time-based reset: a gap longer than ``reset_gap_s`` (or a stamp going back) empties
  the buffer, so poses from before a detection dropout are never mixed in;
- warm-up uses the newest ``k`` taps of ``fir_weight`` for the ``k`` samples held (the
  original output the first N poses unfiltered).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.estimator.core import Estimator
from tagvio.geometry import align_quaternion_signs, markley_mean, weighted_mean_position

F64 = NDArray[np.float64]


class Fir:
    """Weighted moving average of (p, q); ``weights[0]`` = oldest tap, ``weights[-1]`` = newest."""

    def __init__(self, weights: tuple[float, ...], reset_gap_s: float) -> None:
        self.weights = np.asarray(weights, dtype=np.float64)
        self.reset_gap_ns = int(reset_gap_s * 1e9)
        self.buf: deque[tuple[int, F64, F64]] = deque(maxlen=len(self.weights))
        self.resets = 0

    def reset(self) -> None:
        """Empty the buffer."""
        self.buf.clear()

    def push(self, stamp_ns: int, p: F64, q: F64) -> tuple[F64, F64]:
        """Add one pose and return the filtered pose."""
        if self.buf:
            last = self.buf[-1][0]
            if stamp_ns < last or (self.reset_gap_ns > 0 and stamp_ns - last > self.reset_gap_ns):
                self.buf.clear()
                self.resets += 1
            elif stamp_ns == last:
                self.buf.pop()  # the same frame again: replace, do not double-count
        self.buf.append((stamp_ns, np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)))
        k = len(self.buf)
        w = self.weights[-k:]
        ps = np.array([b[1] for b in self.buf])
        qs = align_quaternion_signs(np.array([b[2] for b in self.buf]), self.buf[-1][2])
        return weighted_mean_position(ps, w), markley_mean(qs, w)


class FirStage:
    """``<method>+fir``: any estimator followed by the FIR on its valid output poses.

    The covariance passed through is the newest frame's (the FIR lags in motion, so the
    averaged-variance figure would be optimistic). A change of the inner estimator's
    reset_counter empties the buffer too.
    """

    def __init__(self, inner: Estimator, weights: tuple[float, ...], reset_gap_s: float) -> None:
        self.inner = inner
        self.name = f"{inner.name}+fir"
        self.fir = Fir(weights, reset_gap_s)
        self._rc: int | None = None

    def reset(self) -> None:
        """Forget the FIR buffer and the inner estimator's state."""
        self.fir.reset()
        self.inner.reset()

    def update(self, det: dict[str, Any], ekf: dict[str, Any] | None) -> dict[str, Any]:
        """Run the inner estimator, then filter its pose."""
        msg = self.inner.update(det, ekf)
        msg["estimator"] = self.name
        if not msg["valid"]:
            return msg
        if self._rc is not None and msg["reset_counter"] != self._rc:
            self.fir.reset()
        self._rc = msg["reset_counter"]
        p, q = self.fir.push(int(msg["stamp_ns"]), np.asarray(msg["p"]), np.asarray(msg["q"]))
        msg["p"] = [float(v) for v in p]
        msg["q"] = [float(v) for v in q]
        return msg
