"""``iqr``: weighted interquartile fences per axis on the body positions (thesis 3.6.3).

Thesis: sort by x, y and z; on each axis remove the values outside
[Q1 - 1.5 IQR, Q3 + 1.5 IQR]; the inliers are the intersection of the three axes; the
data are weighted by tag size. Here, per axis, the weighted quantile Q(p) interpolates the
sorted values at their mid-point cumulative weights (c_i = (sum_{j<i} w_j + w_i/2) / W),
so the rule is symmetric in both tails and a tag's weight counts where it sits.

The original code (ORIGINAL-CODE.md 6.5) instead kept the items whose *inclusive*
cumulative weight lay in [bW, (1-b)W] (b = iqr_boundaries = 0.125): no fences, and the
last element of every sorted axis was always removed, whatever its weight. Here
``iqr_quantile`` (default 0.25; the seed's iqr_boundaries maps onto it) and ``iqr_k``
(1.5) define the fences, and nothing is dropped just for being last.

Behaviour by count: 1 tag -> kept (IQR 0, it is the quartiles); 2 tags -> both kept (the
fences of two points always contain them); 3+ tags -> a tag outside the fences on any
axis is rejected. If every tag were rejected (impossible with k >= 0, the weighted median
lies inside), all are kept.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from services.estimator.config import Params
from services.estimator.core import Candidate
from services.estimator.thesis import FilterContext, active

NAME = "iqr"
AXES = "xyz"


def weighted_quantile(values: NDArray[np.float64], weights: NDArray[np.float64], p: float) -> float:
    """Weighted quantile at mid-point cumulative weights (linear interpolation, clamped)."""
    order = np.argsort(values, kind="stable")
    v = values[order]
    w = weights[order]
    c = (np.cumsum(w) - 0.5 * w) / w.sum()
    return float(np.interp(p, c, v))


def fences(
    values: NDArray[np.float64], weights: NDArray[np.float64], q: float, k: float
) -> tuple[float, float]:
    """(low, high) fences Q(q) - k IQR, Q(1-q) + k IQR."""
    q1 = weighted_quantile(values, weights, q)
    q3 = weighted_quantile(values, weights, 1.0 - q)
    iqr = q3 - q1
    return q1 - k * iqr, q3 + k * iqr


class IqrFilter:
    """Per-axis weighted IQR fences, intersection of the three axes."""

    name = NAME

    def __init__(self, params: Params) -> None:
        self.params = params

    def apply(self, cands: list[Candidate], ctx: FilterContext) -> None:
        """Reject tags outside the fences on any axis."""
        act = active(cands)
        if len(act) < 3:
            return
        P = np.array([c.p for c in act])
        w = np.array([c.weight for c in act])
        tol = self.params.iqr_tolerance_m
        bad: dict[int, str] = {}
        for ax in range(3):
            lo, hi = fences(P[:, ax], w, self.params.iqr_quantile, self.params.iqr_k)
            for i in np.nonzero((P[:, ax] < lo - tol) | (P[:, ax] > hi + tol))[0]:
                bad.setdefault(int(i), f"iqr: {AXES[ax]} {P[i, ax]:.3f} outside [{lo:.3f}, {hi:.3f}]")
        if len(bad) == len(act):
            ctx.flags.append("iqr_all_rejected")
            return
        for i, reason in bad.items():
            act[i].inlier = False
            act[i].reason = reason


FILTER = IqrFilter
