"""Online re-learning of a quarantined tag's pose from the frames that say where it really is.

A quarantined tag (quarantine.py) that is seen in a frame whose pose the trusted tags fix
(at least ``min_tags`` inlier tags) is a measurement of where the tag really is::

    T_WA,seen = T_WC · T_CA        (T_WC from the trusted tags, T_CA the tag's own IPPE pose)

Its position carries two independent errors, both first-order Gaussian: the accepted
pose's covariance (the trusted tags' corners) moved to the tag through the lever arm, and
the tag's own pose in the camera frame ((J^T J)^-1 sigma^2 of its four corners). Per tag,
consecutive samples are fused with those covariances (information-weighted mean: the
maximum-likelihood position given the samples, to first order); the rotation is the
Markley mean of the samples' rotations. The run is accepted when ``frames`` samples agree:
each within ``chi2`` (Mahalanobis distance squared, 3 dof) of the fused position. A sample
that does not agree with the run (the tag was moved again, a second print seen instead)
starts a new run. Pure state, no clocks: the estimator feeds it samples and applies the
learned pose (in memory, for this run).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tagvio.geometry import markley_mean, rot_to_quat, unit_quat_to_rot

F64 = NDArray[np.float64]
RELEARNED = "multitag: re-learned at"  # how the candidate reason of a tag used at its learned place starts


@dataclass
class Sample:
    """One frame's view of a tag: T_WA seen (4x4) and the covariance of its position (3x3)."""

    T_WA: F64
    cov_p: F64


@dataclass
class Learned:
    """A re-learned place: T_WA, from ``n`` samples, position sigma (m), worst Mahalanobis^2."""

    T_WA: F64
    n: int
    sigma_m: float
    worst_chi2: float


def fuse(samples: list[Sample]) -> tuple[F64, F64, F64]:
    """(information-weighted mean position, its covariance, Mahalanobis^2 of each sample from it)."""
    info = np.array([np.linalg.inv(s.cov_p) for s in samples])  # (n, 3, 3)
    seen = np.array([s.T_WA[:3, 3] for s in samples])
    cov = np.linalg.inv(info.sum(axis=0))
    p = cov @ np.einsum("nij,nj->i", info, seen)
    e = seen - p
    return p, cov, np.einsum("ni,nij,nj->n", e, info, e)


@dataclass
class TagRelearner:
    """Per tag id, the current run of agreeing samples (frames = 0: disabled)."""

    frames: int
    chi2: float
    min_tags: int
    _runs: dict[int, list[Sample]] = field(default_factory=dict)

    @property
    def enabled(self) -> bool:
        """Whether re-learning is on."""
        return self.frames > 0

    def reset(self) -> None:
        """Forget every run (an explicit estimator reset)."""
        self._runs.clear()

    def forget(self, tid: int) -> None:
        """Drop the tag's run (it fit its place again, was seen twice in a frame, or was re-admitted)."""
        self._runs.pop(tid, None)

    def add(self, tid: int, sample: Sample) -> Learned | None:
        """Add one frame's sample of tag ``tid``; the learned place once ``frames`` samples agree."""
        run = self._runs.setdefault(tid, [])
        run.append(sample)
        p, cov, d2 = fuse(run)
        if float(d2.max()) > self.chi2:
            # the run no longer agrees: a new run from the newest (moved again, or the other print)
            run[:] = [sample]
            return None
        if len(run) < self.frames:
            return None
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = unit_quat_to_rot(_mean_rotation(run)), p
        self._runs.pop(tid)
        return Learned(T, len(run), float(np.sqrt(np.trace(cov) / 3.0)), float(d2.max()))


def _mean_rotation(run: list[Sample]) -> F64:
    """Markley mean of the samples' rotations (each sign-free), equal weights."""
    Q = np.array([rot_to_quat(s.T_WA[:3, :3]) for s in run])
    return markley_mean(Q, np.ones(len(Q)))
