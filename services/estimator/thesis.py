"""The thesis' pipeline (section 3.6): per-tag body poses -> outlier filters -> weighted means.

A thesis estimator is a chain of filters (``two-size+iqr``: just_two_size, then the IQR,
the V3 order), then the size-weighted translation mean (eq. 15) and Markley's quaternion
mean (eq. 16) over the surviving tags. Each filter lives in its own file under
``methods/`` and marks candidates as outliers with a reason; it never deletes them, so
the viewer can show what was rejected and why.

Reported covariance: the weighted spread of the inlier positions (and rotations) divided
by the effective sample count, floored by pos_sigma_floor_m / rot_sigma_floor_rad. It is
an empirical figure, not a propagated one (multitag gives the propagated one).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from services.estimator.config import Params
from services.estimator.core import (
    Candidate,
    MapCache,
    PoseOut,
    candidates_of,
    observations,
    vision_pose,
)
from services.estimator.jumpgate import jump_gate
from tagvio.geometry import HAMILTON, QUAT_CONJUGATE_SIGNS, invert, markley_mean, weighted_mean_position
from tagvio.tagmap import TagMap

F64 = NDArray[np.float64]


@dataclass
class FilterContext:
    """What a filter may look at besides the candidates."""

    params: Params
    stamp_ns: int
    ekf: dict[str, Any] | None
    previous: tuple[int, F64, F64] | None  # (stamp_ns, p, q) of the last output pose
    flags: list[str] = field(default_factory=list)  # anomalies (counted in Health by the service)


class Filter(Protocol):
    """An outlier filter: marks ``inlier=False`` with a reason on the candidates it rejects."""

    name: str

    def apply(self, cands: list[Candidate], ctx: FilterContext) -> None:
        """Judge the candidates that are still inliers."""
        ...


def active(cands: list[Candidate]) -> list[Candidate]:
    """The candidates still marked inlier."""
    return [c for c in cands if c.inlier]


def small_angles(Q: F64, q: F64) -> F64:
    """Small-angle vectors (N, 3), map axes, of R(Q_i) R(q)^T: 2 * vec(Q_i ⊗ q*) sign-aligned.

    Q_i ⊗ q* is linear in Q_i: one (N, 4) @ (4, 4) product with the right-multiplication
    matrix of q* (HAMILTON contracted with q*).
    """
    prod = np.dot(Q, np.dot(HAMILTON, q * QUAT_CONJUGATE_SIGNS).T)
    w = prod[:, 0]
    return 2.0 * prod[:, 1:] * np.sign(np.where(w == 0, 1.0, w))[:, None]


class ThesisEstimator:
    """Filters in sequence, then the weighted means (thesis eq. 15 and 16)."""

    def __init__(self, name: str, filters: list[Filter], tag_map: TagMap, T_BC: F64, params: Params) -> None:
        self.name = name
        self.filters = filters
        self.params = params
        self.cache = MapCache(tag_map, params.frame_weight)
        self.T_CB = invert(T_BC)
        self.previous: tuple[int, F64, F64] | None = None
        self.last_flags: list[str] = []
        self.gate = jump_gate(params)

    def reset(self) -> None:
        """Forget the previous pose."""
        self.previous = None
        self.gate.forget()

    def update(self, det: dict[str, Any], ekf: dict[str, Any] | None) -> dict[str, Any]:
        """One VisionPose from one Detections message."""
        t0 = time.perf_counter()
        obs = observations(det, self.cache, self.T_CB)
        cands = candidates_of(obs)
        stamp = int(det.get("stamp_ns", 0))
        ctx = FilterContext(self.params, stamp, ekf, self.previous)
        out = PoseOut(n_tags=obs.n_tags, candidates=cands)
        for f in self.filters:
            if cands:
                f.apply(cands, ctx)
        keep = active(cands)
        if keep:
            w = np.array([c.weight for c in keep])
            P = np.array([c.p for c in keep])
            Q = np.array([c.q for c in keep])
            p = weighted_mean_position(P, w)
            q = markley_mean(Q, w)
            verdict = self.gate.check(stamp, p, q)
            if verdict == "held":
                ctx.flags.append("jump_held")
            else:
                out.valid, out.p, out.q, out.n_used = True, p, q, len(keep)
                out.cov = self._spread(P, Q, w, p, q)
                out.quality = max(1, min(100, round(100 * (1 - math.exp(-len(keep) / 3.0)))))
                if verdict == "reset":
                    ctx.flags.append("reset")
                self.previous = (stamp, p, q)
        self.last_flags = ctx.flags
        return vision_pose(
            det,
            self.name,
            out,
            reset_counter=self.gate.reset_counter,
            compute_ms=(time.perf_counter() - t0) * 1e3,
        )

    def _spread(self, P: F64, Q: F64, w: F64, p: F64, q: F64) -> F64:
        W = w.sum()
        n_eff = W * W / float((w * w).sum())
        # weighted second moments of (dp, dr) in one product: (6, N) @ (N, 6)
        D = np.empty((len(P), 6))
        D[:, :3] = P - p
        D[:, 3:] = small_angles(Q, q)
        S = np.dot((D * w[:, None]).T, D) / (W * n_eff)
        cov = np.zeros((6, 6))
        cov[:3, :3] = S[:3, :3]
        cov[3:, 3:] = S[3:, 3:]
        cov.flat[0:21:7] += self.params.pos_sigma_floor_m**2
        cov.flat[21::7] += self.params.rot_sigma_floor_rad**2
        return cov
