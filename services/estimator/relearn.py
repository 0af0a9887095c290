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
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from tagvio.geometry import exp_so3, markley_mean, rot_to_quat, skew, unit_quat_to_rot

F64 = NDArray[np.float64]
RELEARNED = "multitag: re-learned at"  # how the candidate reason of a tag used at its learned place starts


class Projection(Protocol):
    """What :func:`refine` needs of multitag's Projector."""

    def residuals(self, R: F64, t: F64, X: F64, U: F64, W: F64 | None = None) -> tuple[F64, F64]:
        """(r (M, 2) px, X_C (M, 3)) of world points X at T_CW (R, t) against pixels U."""
        ...

    def jacobian(self, Xc: F64, W: F64 | None = None) -> F64:
        """D r / d (dt, dθ) (M, 2, 6) at camera-frame points Xc."""
        ...


@dataclass
class Sample:
    """One frame's view of a tag.

    T_WA seen (4x4), the covariance of its position (3x3), and what :func:`refine` needs:
    the frame's T_CW (R, t) from the trusted tags, the tag's undistorted corners U (4, 2)
    and their raw-pixel metric W (4, 2, 2) or None.
    """

    T_WA: F64
    cov_p: F64
    R_CW: F64
    t_CW: F64
    U: F64
    W: F64 | None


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

    def add(self, tid: int, sample: Sample, proj: Projection, X_A: F64) -> Learned | None:
        """Add one frame's sample of tag ``tid``; the learned place once ``frames`` samples agree.

        ``X_A`` (4, 3): the tag's corners in its own frame (for :func:`refine`).
        """
        run = self._runs.setdefault(tid, [])
        run.append(sample)
        _, _, d2 = fuse(run)
        if float(d2.max()) > self.chi2:
            # the run no longer agrees: a new run from the newest (moved again, or the other print)
            run[:] = [sample]
            return None
        if len(run) < self.frames:
            return None
        p, cov, d2 = fuse(run)
        q = _mean_rotation(run)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = unit_quat_to_rot(q), p
        self._runs.pop(tid)
        T = refine(proj, run, X_A, T)
        return Learned(T, len(run), float(np.sqrt(np.trace(cov) / 3.0)), float(d2.max()))


def refine(proj: Projection, run: list[Sample], X_A: F64, T0: F64, iters: int = 10) -> F64:
    """T0 with the rotation that best reprojects the tag's corners into every frame of ``run``.

    Gauss-Newton on the rotation about the tag's centre c (X_W' = exp(dφ)(X_W - c) + c), the
    frames' camera poses and c held. One tag's IPPE rotation is poorly determined (a
    degree or more for a small or far tag, and the Markley mean of them keeps a bias), the
    same corners seen from many viewpoints pin it; the re-admitted tag's corners, not only
    its centre, enter every later solve. The centre stays the fused position, whose
    covariances include the camera poses' uncertainty that this fit ignores (measured on
    TagSLAM test 1: refining the centre too made the poses after re-admission worse,
    4.1 against 2.9 cm).
    """
    T = T0.copy()
    c = T[:3, 3]
    for _ in range(iters):
        X_W = X_A @ T[:3, :3].T + c
        A = -skew_rows(X_W - c)  # (4, 3, 3): d X_W / d dφ
        H, g = np.zeros((3, 3)), np.zeros(3)
        for s in run:
            r, Xc = proj.residuals(s.R_CW, s.t_CW, X_W, s.U, s.W)
            J = np.einsum("mij,jk,mkl->mil", proj.jacobian(Xc, s.W)[:, :, :3], s.R_CW, A).reshape(-1, 3)
            H += J.T @ J
            g += J.T @ r.reshape(-1)
        d = -np.linalg.solve(H + 1e-9 * np.eye(3), g)
        T[:3, :3] = exp_so3(d) @ T[:3, :3]
        if float(np.abs(d).max()) < 1e-9:
            break
    return T


def skew_rows(v: F64) -> F64:
    """[v_i]x for each row of v (n, 3): (n, 3, 3)."""
    return np.array([skew(x) for x in v])


def _mean_rotation(run: list[Sample]) -> F64:
    """Markley mean of the samples' rotations (each sign-free), equal weights."""
    Q = np.array([rot_to_quat(s.T_WA[:3, :3]) for s in run])
    return markley_mean(Q, np.ones(len(Q)))
