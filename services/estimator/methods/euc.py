"""``euc``: Euclidean distance to the autopilot's EKF position, growing threshold (thesis 3.6.3).

Thesis eq. 17-18: d_i = |p_i - p_EKF|; T_i is an outlier iff d_i > d_max. If the kept
fraction is below ``euc_outlier_ratio``, d_max grows by ``euc_dist_to_increase`` and the
test repeats; after ``euc_dist_iteration`` thresholds without success every tag is kept
again and an anomaly is flagged (``euc_iteration_limit``, counted in Health).

Differences from the original code (ORIGINAL-CODE.md 6.7): the candidates here are BODY
positions (lever arm applied) and so is the EKF position, so the distance compares like
with like (the original compared camera positions with the EKF body position, 0.1-0.15 m
apart, more than euc_dist_max). Odometry older than ``euc_ekf_max_age_s`` is not used.
Reference when there is no usable EKF (or euc_use_ekf is false): the previous output
pose if it is not older than ``euc_ekf_max_age_s``; with no reference at all nothing is
rejected (flag ``euc_no_reference``).
"""

from __future__ import annotations

import numpy as np

from services.estimator.config import Params
from services.estimator.core import Candidate
from services.estimator.thesis import FilterContext, active

NAME = "euc"


def reference(ctx: FilterContext) -> np.ndarray | None:
    """The EKF body position (or the previous pose) to measure distances from, or None."""
    p = ctx.params
    max_age_ns = int(p.euc_ekf_max_age_s * 1e9)

    def fresh(stamp: int) -> bool:
        return max_age_ns <= 0 or abs(ctx.stamp_ns - stamp) <= max_age_ns

    if p.euc_use_ekf and ctx.ekf is not None and fresh(int(ctx.ekf["stamp_ns"])):
        return np.asarray(ctx.ekf["p"], dtype=np.float64)
    if ctx.previous is not None and fresh(ctx.previous[0]):
        return ctx.previous[1]
    return None


class EucFilter:
    """Growing-threshold distance test against the EKF position."""

    name = NAME

    def __init__(self, params: Params) -> None:
        self.params = params
        self.last_threshold: float | None = None
        self.last_iterations = 0

    def apply(self, cands: list[Candidate], ctx: FilterContext) -> None:
        """Reject tags farther than the first threshold that keeps enough of them."""
        act = active(cands)
        ref = reference(ctx)
        self.last_threshold = None
        self.last_iterations = 0
        if ref is None:
            ctx.flags.append("euc_no_reference")
            return
        p = self.params
        d = np.linalg.norm(np.array([c.p for c in act]) - ref, axis=1)
        for k in range(p.euc_dist_iteration):
            thr = p.euc_dist_max + k * p.euc_dist_to_increase
            kept = d <= thr
            self.last_iterations = k + 1
            if kept.sum() / len(act) >= p.euc_outlier_ratio:
                self.last_threshold = thr
                for c, ok, di in zip(act, kept, d, strict=True):
                    if not ok:
                        c.inlier = False
                        c.reason = f"euc: {di:.3f} m from the EKF position > {thr:.3f} m"
                return
        ctx.flags.append("euc_iteration_limit")


FILTER = EucFilter
