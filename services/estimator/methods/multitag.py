"""``multitag``: one pose from all corners of all tags at once (joint PnP over the map).

1. Hypotheses: both IPPE solutions T_CA of every tag, as T_CW = T_CA · inv(T_WA), plus
   the previous pose when it is recent; each is scored by a truncated squared
   reprojection error over the corners of ALL tags (min(r^2, reject_px^2)), so a wrong
   hypothesis or a misdecoded tag cannot win by being consistent with itself alone.
2. Refinement: Levenberg-Marquardt on the 6 parameters of T_CW (left perturbation
   X_C' = exp([dθ]) X_C + dt), analytic Jacobian, robust loss (Huber or Cauchy, IRLS);
   a compiled loop (tagvio/pnp_kernel.pyx), as are the scoring of step 1 and J^T J of step 4.
3. Rejection: a tag whose worst corner stays more than ``reject_px`` from the joint
   solution is rejected with a reason (one corner off: occluded or displaced corner;
   all corners off: misdecoded id or wrong map entry); the inliers are re-solved with
   plain least squares (the maximum-likelihood estimate under Gaussian corner noise).
4. Covariance: (J^T J)^-1 sigma_px^2 for (dt, dθ), propagated to (x, y, z, rx, ry, rz)
   of T_WB (rotation as small angles about the map axes).
5. Ambiguity: with one or two inlier tags the best alternative hypothesis is refined too;
   if its error is comparable (ratio above ambiguity_ratio_max) the previous pose decides
   (quality capped at 30) or, without one, no pose is published.
6. The motion prior and the jump gate (jumpgate.py): a pose beyond the gate from the prior
   (the EKF, else the track) on fewer than ``jump_min_tags`` inlier tags is solved again on
   the tags that agree with the prior; if none do it is held, and only a jump on enough tags
   can be confirmed (reset_counter counts re-initialisations and confirmed jumps). Without a
   prior (start-up, after a gap) a pose on fewer than ``jump_min_tags`` tags waits for
   consensus: more distinct tags behind it, over the frames agreeing on it, than tags in view
   against it (flag ``no_consensus``). A track so begun while a tag in view contradicts it
   publishes nothing until a frame's position sigma is <= ``contested_start_sigma_m`` or two
   or more tags agree and none contradicts them (flag ``contested_start``). Then the optional
   temporal stage (``temporal: fir | cv``).
7. Per-tag consistency (quarantine.py): each accepted pose judges every tag in view; a tag
   whose corners all miss it ``quarantine_frames`` times in a row is left out of step 1 until
   it fits again (a tag that is not where the map says cannot move the drone later, when
   it is seen alone).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from services.estimator.config import Params
from services.estimator.core import (
    Candidate,
    MapCache,
    ObsSet,
    PoseOut,
    candidates_of,
    observations,
    vision_pose,
)
from services.estimator.fir import Fir
from services.estimator.jumpgate import jump_gate
from services.estimator.quarantine import TagConsistency
from services.estimator.relearn import RELEARNED, Learned, Sample, TagRelearner
from tagvio import pnp_kernel
from tagvio.camera_model import CameraModel
from tagvio.geometry import invert, rot_to_quat, rotation_angle, skew
from tagvio.obs_kernel import raw_metric_plumb_bob
from tagvio.tagmap import TagMap
from tagvio.tagpose import corner_poses

F64 = NDArray[np.float64]
NAME = "multitag"
HELD = "multitag: jump held until the next frames confirm it"
NO_CONSENSUS = (
    "multitag: no track yet and {n} tag(s) behind this pose, {against} in view against it: "
    "held until more tags or frames agree (start-up consensus)"
)
CONTESTED = (
    "multitag: contested start (no motion prior, a tag in view contradicts the pose): "
    "position sigma {sigma:.1f} cm > {limit:.1f} cm"
)


class Projector:
    """Pinhole projection in the (undistorted) K: residuals (tagvio.pnp_kernel) and the analytic Jacobian."""

    def __init__(self, K: F64) -> None:
        self.fx, self.fy = float(K[0, 0]), float(K[1, 1])
        self.cx, self.cy = float(K[0, 2]), float(K[1, 2])

    def residuals(self, R: F64, t: F64, X: F64, U: F64, W: F64 | None = None) -> tuple[F64, F64]:
        """(r (M, 2) = projection - observation in px (whitened by W), X_C (M, 3))."""
        return pnp_kernel.residuals(R, t, X, U, W, self.fx, self.fy, self.cx, self.cy)

    def jacobian(self, Xc: F64, W: F64 | None = None) -> F64:
        """D r / d (dt, dθ): (M, 2, 6).

        numpy, apart from the solver's compiled one: synth.crb_body_position builds the
        Cramer-Rao bound the estimator's covariance is tested against from it.
        """
        x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        iz = 1.0 / z
        iz2 = iz * iz
        M = len(Xc)
        J = np.empty((M, 2, 6))
        fx, fy = self.fx, self.fy
        # d proj / d Xc
        a0, a2 = fx * iz, -fx * x * iz2
        b1, b2 = fy * iz, -fy * y * iz2
        J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = a0, 0.0, a2
        J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = 0.0, b1, b2
        # d Xc / d dθ = -[Xc]x  ->  columns: (0, z, -y), (-z, 0, x), (y, -x, 0)
        J[:, 0, 3] = a2 * y
        J[:, 0, 4] = a0 * z - a2 * x
        J[:, 0, 5] = -a0 * y
        J[:, 1, 3] = -b1 * z + b2 * y
        J[:, 1, 4] = -b2 * x
        J[:, 1, 5] = b1 * x
        if W is not None:
            J = np.einsum("mij,mjk->mik", W, J)
        return J


def solve_pose(
    proj: Projector,
    R: F64,
    t: F64,
    X: F64,
    U: F64,
    *,
    loss: str = "none",
    scale: float = 1.0,
    max_iter: int = 10,
    W: F64 | None = None,
) -> tuple[F64, F64, F64, F64]:
    """Levenberg-Marquardt refinement of T_CW (R, t) on world points X and pixels U.

    ``W`` (M, 2, 2), optional: per-corner d(raw px)/d(undistorted px), so that residuals and
    the loss are measured in raw image pixels, where the corner noise lives.

    Points behind the camera get zero weight and a constant penalty (they cannot pull the
    solution, and a step that moves more points behind costs more). Returns (R, t, r, X_C)
    with r the final residuals (M, 2) and X_C (M, 3) the camera-frame points there. The
    loop is compiled (tagvio/pnp_kernel.pyx: the cost, the damping schedule and the stops).
    """
    return pnp_kernel.lm_pose(R, t, X, U, W, loss, scale, max_iter, proj.fx, proj.fy, proj.cx, proj.cy)


def normal_matrix(proj: Projector, Xc: F64, W: F64 | None = None) -> F64:
    """J^T J (6, 6) of the residuals at camera-frame points Xc (M, 3) (J as :meth:`Projector.jacobian`)."""
    return pnp_kernel.normal_matrix(Xc, W, proj.fx, proj.fy)


class ConstantVelocity:
    """Per-axis constant-velocity Kalman filter on position (white-acceleration model)."""

    def __init__(self, accel_sigma: float) -> None:
        self.q = accel_sigma**2
        self.x: F64 | None = None  # (6,) p, v
        self.P = np.zeros((6, 6))
        self.stamp = 0

    def reset(self) -> None:
        """Forget the state."""
        self.x = None

    def update(self, stamp_ns: int, p: F64, Rp: F64) -> tuple[F64, F64]:
        """Filter one position measurement with covariance Rp; returns (p, cov_p)."""
        if self.x is None or stamp_ns <= self.stamp:
            self.x = np.concatenate([p, np.zeros(3)])
            self.P = np.zeros((6, 6))
            self.P[:3, :3] = Rp
            self.P[3:, 3:] = np.eye(3) * 1.0
            self.stamp = stamp_ns
            return p.copy(), Rp.copy()
        dt = (stamp_ns - self.stamp) * 1e-9
        self.stamp = stamp_ns
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        G = np.zeros((6, 3))
        G[:3] = np.eye(3) * 0.5 * dt * dt
        G[3:] = np.eye(3) * dt
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + self.q * (G @ G.T)
        S = self.P[:3, :3] + Rp
        Kg = self.P[:, :3] @ np.linalg.inv(S)
        self.x = self.x + Kg @ (p - self.x[:3])
        self.P = self.P - Kg @ self.P[:3, :]
        return self.x[:3].copy(), self.P[:3, :3].copy()


@dataclass
class _Frame:
    """One Detections message's working set inside :meth:`MultiTagEstimator.update`.

    ``usable`` indexes the ObsSet rows with finite corners; X (4n, 3) / U (4n, 2) are their
    world corners and undistorted pixels, Wt the raw-pixel metric, T_AW their map inverses.
    """

    det: dict[str, Any]
    stamp: int
    obs: ObsSet
    out: PoseOut
    by_id: dict[int, Candidate]
    usable: NDArray[np.intp]
    finite: NDArray[np.intp]  # usable + the quarantined tags with corners (all are judged)
    T_AW_all: F64  # (N, 4, 4) inverse tag poses of the ObsSet rows (re-learned places applied)
    learned: dict[int, F64]  # ObsSet row -> the re-learned T_WA it is solved at
    ekf: dict[str, Any] | None = None
    X: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    U: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    Wt: F64 | None = None
    ids_u: list[int] = field(default_factory=list)
    T_AW: F64 = field(default_factory=lambda: np.zeros((0, 4, 4)))
    prev: tuple[int, F64, F64] | None = None


@dataclass
class _Solution:
    """The joint solve on the inlier tags: mask, T_CW (R, t), residuals, inlier corners.

    ``Xc``: the inlier corners in the camera frame at (R, t), as the solve left them (the
    covariance and the per-tag verdicts reuse them).
    """

    inl: NDArray[np.bool_]
    R: F64
    t: F64
    r: F64
    Xi: F64
    Ui: F64
    Wi: F64 | None
    Xc: F64


class MultiTagEstimator:
    """Joint multi-tag pose (see the module docstring)."""

    name = NAME

    def __init__(self, tag_map: TagMap, T_BC: F64, camera: CameraModel | None, params: Params) -> None:
        self.params = params
        self.cache = MapCache(tag_map, params.frame_weight)
        self.T_BC = np.asarray(T_BC, dtype=np.float64)
        self.T_CB = invert(self.T_BC)
        self.camera = camera
        self.proj = None if camera is None else Projector(camera.K)
        self.gate = jump_gate(params)
        self.prev: tuple[int, F64, F64] | None = None  # (stamp, R_CW, t_CW)
        self.fir = Fir(params.fir_weight, params.fir_reset_gap_s)
        self.cv = ConstantVelocity(params.cv_accel_sigma)
        self.last_flags: list[str] = []
        self.last_events: list[str] = []  # log lines (a tag quarantined or back)
        self.consistency = TagConsistency(params.quarantine_frames, params.quarantine_release_frames)
        self.relearner = TagRelearner(params.relearn_frames, params.relearn_chi2, params.relearn_min_tags)
        self.places: dict[int, list[F64]] = {}  # tag id -> re-learned T_WA (two: two prints; in memory)
        self._twice: set[int] = set()  # quarantined ids whose current run saw a second print fit its place
        self._contested = False  # the track began beside a contradicting tag and has not published yet
        self._contested_logged = False  # its first held frame has logged the line
        self._metric_cam: tuple[CameraModel, bool] | None = None  # (camera, raw metric needed)
        self._skew_pCB = skew(self.T_CB[:3, 3])
        self._cols: dict[int, NDArray[np.intp]] = {}  # _score_cols by tag count

    def set_camera(self, camera: CameraModel) -> None:
        """Use this camera (e.g. once CameraInfo arrives)."""
        self.camera = camera
        self.proj = Projector(camera.K)

    def reset(self) -> None:
        """Forget the previous pose and the temporal state."""
        self.prev = None
        self.gate.forget()
        self.fir.reset()
        self.cv.reset()
        self.consistency.reset()
        self.relearner.reset()
        self.places.clear()
        self._twice.clear()
        self._contested = False
        self._contested_logged = False

    # -- helpers ---------------------------------------------------------------------

    def _fill_poses(self, det: dict[str, Any]) -> dict[str, Any]:
        """Compute IPPE solutions for tags that came without them (needs the camera)."""
        tags = det.get("tags") or []
        if self.camera is None or all(t.get("poses") for t in tags):
            return det
        new_tags = []
        for t in tags:
            e = self.cache.get(int(t["id"]))
            if not t.get("poses") and e is not None and t.get("corners_undist_px") is not None:
                t = {
                    **t,
                    "poses": corner_poses(self.camera, np.asarray(t["corners_undist_px"]), e[0]),
                    "size_m": e[0],
                }
            new_tags.append(t)
        return {**det, "tags": new_tags}

    def _raw_metric(self, U: F64) -> F64 | None:
        """d(raw px)/d(undistorted px) (M, 2, 2) at undistorted corners U, or None without distortion.

        The corner noise is isotropic in the raw image; measuring residuals through this
        Jacobian makes the least squares the maximum-likelihood estimate to first order
        (it matters for strong lenses such as fisheyes, where undistortion stretches the
        periphery).
        """
        cam = self.camera
        if cam is None or not self.params.raw_pixel_metric:
            return None
        if self._metric_cam is None or self._metric_cam[0] is not cam:
            self._metric_cam = (cam, bool(cam.has_distortion or cam.model == "equidistant"))
        if not self._metric_cam[1]:
            return None
        h = 0.05  # px
        if cam.model == "plumb_bob":  # compiled: the same doubles as below, without numpy's dispatch
            return raw_metric_plumb_bob(np.ascontiguousarray(U), cam.fx, cam.fy, cam.cx, cam.cy, cam.D, h)
        xn = (U - cam.K[:2, 2]) / np.array([cam.fx, cam.fy])
        dx = np.array([h / cam.fx, 0.0])
        dy = np.array([0.0, h / cam.fy])
        pts = np.concatenate([xn, xn + dx, xn + dy])
        raw = cam.distort_normalized(pts).reshape(3, -1, 2)
        W = np.empty((len(U), 2, 2))
        W[:, :, 0] = (raw[1] - raw[0]) / h
        W[:, :, 1] = (raw[2] - raw[0]) / h
        return W

    def _fresh_prev(self, stamp: int) -> tuple[int, F64, F64] | None:
        if self.prev is None:
            return None
        age = (stamp - self.prev[0]) * 1e-9
        return self.prev if 0 <= age <= self.params.prior_max_age_s else None

    # -- the estimate ------------------------------------------------------------------

    def update(self, det: dict[str, Any], ekf: dict[str, Any] | None) -> dict[str, Any]:
        """One VisionPose from one Detections message (ekf: the motion prior, jumpgate.py)."""
        t0 = time.perf_counter()
        self.last_flags = []
        self.last_events = []
        fr = self._frame(det, ekf)
        self._estimate(fr)
        return vision_pose(
            fr.det,
            self.name,
            fr.out,
            reset_counter=self.gate.reset_counter,
            compute_ms=(time.perf_counter() - t0) * 1e3,
        )

    def _frame(self, det: dict[str, Any], ekf: dict[str, Any] | None) -> _Frame:
        """The frame's map tags, candidates and the tags usable for the solve (corners known, not quarantined)."""
        stamp = int(det.get("stamp_ns", 0))
        det = self._fill_poses(det)
        obs = observations(det, self.cache, self.T_CB)
        cands = candidates_of(obs)
        by_id = {c.id: c for c in cands}
        finite = (
            np.nonzero(np.isfinite(obs.corners_undist).all(axis=(1, 2)))[0] if len(obs) else np.zeros(0, int)
        )
        usable = finite
        quarantined = self.consistency.quarantined
        if quarantined and len(finite):
            out = np.isin(obs.ids[finite], list(quarantined))
            if out.any():
                usable = finite[~out]
                self.last_flags.append("quarantined_tag_left_out")
                for tid in obs.ids[finite[out]].tolist():
                    c = by_id.get(tid)
                    if c is not None:
                        c.inlier, c.reason = False, self.consistency.reason()
        pose_out = PoseOut(n_tags=obs.n_tags, candidates=cands)
        return _Frame(det, stamp, obs, pose_out, by_id, usable, finite, *self._apply_places(obs, stamp), ekf)

    def _apply_places(self, obs: ObsSet, stamp: int) -> tuple[F64, dict[int, F64]]:
        """Move the re-learned tags of ``obs`` to their learned places: (T_AW of every row, row -> learned T_WA).

        Only the solve's inputs move (T_WA, world corners): the candidates keep the body
        pose the map gives (so ``tagvio map check`` still measures against the map).
        """
        T_AW = self.cache.T_AW[obs.rows]
        learned: dict[int, F64] = {}
        if not self.places:
            return T_AW, learned
        prev = self._fresh_prev(stamp)
        for i, tid in enumerate(obs.ids.tolist()):
            T_new = self._place_of(obs, i, self.places.get(tid), prev)
            if T_new is not None and not np.array_equal(T_new, obs.T_WA[i]):
                learned[i] = T_new
                move = T_new @ T_AW[i]  # map place -> learned place
                obs.T_WA[i] = T_new
                obs.corners_world[i] = obs.corners_world[i] @ move[:3, :3].T + move[:3, 3]
                T_AW[i] = invert(T_new)
        return T_AW, learned

    def _place_of(
        self, obs: ObsSet, i: int, places: list[F64] | None, prev: tuple[int, F64, F64] | None
    ) -> F64 | None:
        """The place of ObsSet row ``i`` among its id's learned ones.

        With two (two prints of the id) the one that puts the camera nearest the previous
        pose (without one: the first).
        """
        if not places or len(places) == 1 or prev is None:
            return places[0] if places else None
        p_prev = -prev[1].T @ prev[2]
        T_AC = invert(obs.T_CA[i, 0])
        d = [float(np.linalg.norm((T @ T_AC)[:3, 3] - p_prev)) for T in places]
        return places[int(np.argmin(d))]

    def _gather(self, fr: _Frame) -> None:
        """World points X, undistorted pixels U, the raw-pixel metric and ids of the usable tags."""
        obs, usable = fr.obs, fr.usable
        if len(usable) == len(obs):  # the usual case: every map tag came with its corners
            fr.X = obs.corners_world.reshape(-1, 3)
            fr.U = obs.corners_undist.reshape(-1, 2)
        else:
            fr.X = obs.corners_world[usable].reshape(-1, 3)
            fr.U = obs.corners_undist[usable].reshape(-1, 2)
        fr.ids_u = obs.ids[usable].tolist()
        fr.Wt = self._metric(fr, usable, fr.U)
        fr.T_AW = fr.T_AW_all[usable]

    def _metric(self, fr: _Frame, rows: NDArray[np.intp], U: F64) -> F64 | None:
        """The residual metric of ObsSet ``rows`` (corners U): the raw-pixel metric, times the map's weight.

        A map that gives its tags' position sigmas (a refined one: ``Tag.sigma_m``) makes a
        corner's error the detector's plus the map's. A tag sigma_m off moves its four
        corners together by f sigma_m / z px at depth z, which averages over no corners, so
        each corner's variance is taken as sigma_px^2 + 4 (f sigma_m / z)^2 and its residual
        scaled by sigma_px over that sigma. Tags of equal sigma at equal depth keep their
        relative weights (the solve's pose is the same, its covariance wider); a tag left at its
        nominal place, 5 mm off, counts 1/600 of a solved one (sigma 0) at 0.8 m.
        """
        W = self._raw_metric(U)
        sigma = self.cache.sigma
        if sigma is None or self.proj is None or not len(rows):
            return W
        obs = fr.obs
        z = obs.T_CA[rows, 0, 2, 3]
        z = np.where(np.isfinite(z) & (z > 1e-3), z, 1.0)  # no IPPE pose: 1 m
        s_px = 0.5 * (self.proj.fx + self.proj.fy) * sigma[obs.rows[rows]] / z
        k = np.repeat(1.0 / np.sqrt(1.0 + 4.0 * (s_px / self.params.sigma_px) ** 2), 4)
        if W is None:
            return k[:, None, None] * np.eye(2)
        return W * k[:, None, None]

    def _estimate(self, fr: _Frame) -> None:
        """Steps 1-6 of the module docstring; fills ``fr.out`` (left invalid when no pose)."""
        flags = self.last_flags
        if self.proj is None:
            for cand in fr.out.candidates:
                cand.inlier, cand.reason = False, "multitag: no camera model yet"
            flags.append("no_camera")
            return
        fr.prev = self._fresh_prev(fr.stamp)
        res = self._pipeline(fr) if len(fr.usable) else None
        fr, res = self._fit_in(fr, res)
        if res is not None:
            fr, res = self._against_prior(fr, res)
            fr, res = self._majority(fr, res)
            self._publish(fr, *res)

    def _pipeline(self, fr: _Frame) -> tuple[_Solution, int, bool] | None:
        """Steps 1-5 on ``fr.usable``: (solution, quality cap, candidates touched) or None (no pose)."""
        flags = self.last_flags
        self._gather(fr)
        hyp = self._hypotheses(fr)
        if len(hyp) == 0:
            return None
        score, best, d_best = self._score(fr, hyp)
        R, t, r, Xc_fin, ls_done = self._refine(fr, hyp[best], d_best)
        if ls_done and float(Xc_fin[:, 2].min()) > 1e-6:  # every corner fits, in front: nothing to reject
            inl, reasons = np.ones(len(fr.usable), dtype=bool), dict[int, str]()
        else:
            inl, reasons, R, t, r = self._reject(fr, R, t, r, Xc_fin)
        for i, why in reasons.items():
            c = fr.by_id.get(fr.ids_u[i])
            if c is not None:
                c.inlier, c.reason = False, why
        if not inl.any():
            flags.append("no_consistent_tags")
            return None
        done = ls_done and inl.all()
        sol = self._solve_inliers(fr, inl, R, t, (r, Xc_fin) if done else None)
        quality_cap = self._disambiguate(fr, sol, hyp, score)
        if quality_cap is None:
            return None
        return sol, quality_cap, bool(reasons)

    def _against_prior(
        self, fr: _Frame, res: tuple[_Solution, int, bool]
    ) -> tuple[_Frame, tuple[_Solution, int, bool]]:
        """Step 6, first half: a pose far from the motion prior on too few tags is re-solved.

        The tags that agree with the prior are solved alone; their solution replaces the
        pose if it fits the prior, and the far tags' candidates say why they were left out.
        Without such tags, or when it does not fit, the pose goes to the gate unchanged
        (which holds it).
        """
        sol = res[0]
        if int(sol.inl.sum()) >= self.gate.min_tags or not self.gate.enabled:
            return fr, res
        prior = self.gate.prior(fr.stamp, fr.ekf)
        if prior is None:
            return fr, res
        pos, q, _ = self._covariance(sol)
        if not self.gate.far(prior, pos, q):
            return fr, res
        near = self._body_near(fr, fr.usable, [a[1] for a in prior.poses], self._gate_m())
        if not near.any() or near.all():
            return fr, res
        sub = replace(fr, usable=fr.usable[near])
        res2 = self._pipeline(sub)
        if res2 is None:
            return fr, res
        pos2, q2, _ = self._covariance(res2[0])
        if self.gate.far(prior, pos2, q2):
            return fr, res
        self.last_flags.append("prior_decided")
        why = f"multitag: far from the motion prior ({prior.source}) that the other tags fit"
        for i in np.nonzero(~near)[0].tolist():
            c = fr.by_id.get(fr.ids_u[i])
            if c is not None:
                c.inlier, c.reason = False, why
        return sub, (res2[0], res2[1], True)

    def _majority(
        self, fr: _Frame, res: tuple[_Solution, int, bool]
    ) -> tuple[_Frame, tuple[_Solution, int, bool]]:
        """Without a motion prior, a pose on few tags that more tags reject yields to theirs.

        With fewer than jump_min_tags inlier tags and more tags in view rejected, the
        rejected tags are solved alone, and their pose wins if more tags fit it (at
        start-up one wrong tag that looks largest must not outvote the others; the gate's
        consensus rule then judges the winner).
        """
        sol = res[0]
        n_in = int(sol.inl.sum())
        if n_in >= self.gate.min_tags or 2 * n_in >= len(sol.inl) or not self.gate.enabled:
            return fr, res
        if self.gate.prior(fr.stamp, fr.ekf) is not None:
            return fr, res
        sub = replace(fr, usable=fr.usable[~sol.inl])
        res2 = self._pipeline(sub)
        if res2 is None or int(res2[0].inl.sum()) <= n_in:
            return fr, res
        self.last_flags.append("majority_decided")
        for i in np.nonzero(sol.inl)[0].tolist():
            c = fr.by_id.get(fr.ids_u[i])
            if c is not None:
                c.inlier, c.reason = (
                    False,
                    "multitag: no motion prior yet, and more tags agree on another pose",
                )
        return sub, (res2[0], res2[1], True)

    def _fit_in(
        self, fr: _Frame, res: tuple[_Solution, int, bool] | None
    ) -> tuple[_Frame, tuple[_Solution, int, bool] | None]:
        """Step 7, in the solve: quarantined tags near the pose without them, or the prior, join in.

        Near: one of its IPPE solutions puts the body within the jump gate of that pose or
        of the prior (the right print of a duplicated id, seen beside the wrong one or with
        only one other tag, or alone); the joint solve's rejection then judges it among the
        others as usual.
        """
        if len(fr.finite) == len(fr.usable):  # (usable is finite minus the quarantined tags)
            return fr, res
        held = np.setdiff1d(fr.finite, fr.usable)
        refs = [] if res is None else [self._covariance(res[0])[0]]
        prior = self.gate.prior(fr.stamp, fr.ekf) if self.gate.enabled else None
        refs += [] if prior is None else [a[1] for a in prior.poses]
        if not refs:
            return fr, res
        fit = held[self._body_near(fr, held, refs, self._gate_m())]
        if len(fit) == 0:
            return fr, res
        sub = replace(fr, usable=np.union1d(fr.usable, fit))
        res2 = self._pipeline(sub)
        if res2 is None:
            return fr, res
        return sub, (res2[0], res2[1], True)

    def _corner_errors(self, fr: _Frame, rows: NDArray[np.intp], sol: _Solution) -> F64:
        """Corner residuals (k, 4) px of ObsSet ``rows`` at the solution (inf behind the camera)."""
        assert self.proj is not None
        obs = fr.obs
        every = len(rows) == len(fr.usable) and rows is fr.finite  # (finite = usable: none quarantined)
        if every and sol.Xi is fr.X:  # the solve's own residuals on all of them
            r, Xc = sol.r, sol.Xc
        else:
            U = obs.corners_undist[rows].reshape(-1, 2)
            X = obs.corners_world[rows].reshape(-1, 3)
            r, Xc = self.proj.residuals(sol.R, sol.t, X, U, fr.Wt if every else self._metric(fr, rows, U))
        s = np.sqrt((r * r).sum(axis=1)).reshape(-1, 4)
        return np.where((Xc[:, 2] > 1e-6).reshape(-1, 4), s, np.inf)

    def _gate_m(self) -> float:
        return self.gate.gate_m if self.gate.gate_m > 0 else float("inf")

    def _body_near(
        self, fr: _Frame, rows: NDArray[np.intp], refs: list[F64], radius: float
    ) -> NDArray[np.bool_]:
        """Per ObsSet row: whether one of its IPPE solutions puts the body within ``radius`` of a ref position."""
        obs = fr.obs
        T_CW = obs.T_CA[rows] @ fr.T_AW_all[rows][:, None]  # (n, 2, 4, 4)
        R_WC = np.swapaxes(T_CW[..., :3, :3], -1, -2)
        p_WC = -np.einsum("...ij,...j->...i", R_WC, T_CW[..., :3, 3])
        p_WB = np.einsum("...ij,j->...i", R_WC, self.T_CB[:3, 3]) + p_WC
        d = np.min([np.linalg.norm(p_WB - ref, axis=-1) for ref in refs], axis=0)
        d = np.where(np.isfinite(obs.errs[rows]), d, np.inf)
        return np.asarray(d.min(axis=1) <= radius)

    def _hypotheses(self, fr: _Frame) -> F64:
        """Step 1: the hypotheses T_CW (H, 4, 4).

        T_CW = T_CA · inv(T_WA) for both IPPE solutions of the tags that look largest (their
        single-tag poses are the best determined), plus the previous pose when it is recent.
        """
        obs, usable, p = fr.obs, fr.usable, self.params
        n_u = len(usable)
        has = np.isfinite(obs.errs[usable])  # (n, 2)
        if n_u > p.max_hypothesis_tags:
            c = obs.corners_undist[usable]
            d1, d2 = c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]
            area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
            src = np.sort(np.argsort(-area, kind="stable")[: p.max_hypothesis_tags])
        else:
            src = np.arange(n_u)
        hyp = (obs.T_CA[usable[src]] @ fr.T_AW[src][:, None]).reshape(-1, 4, 4)[has[src].reshape(-1)]
        prev = fr.prev
        if prev is not None:
            Tp = np.eye(4)
            Tp[:3, :3], Tp[:3, 3] = prev[1], prev[2]
            hyp = np.concatenate([hyp, Tp[None]])
        return hyp

    def _score(self, fr: _Frame, hyp: F64) -> tuple[F64, int, F64]:
        """Step 1, scoring: (score per hypothesis, the best one, its squared errors on all corners).

        Truncated scores min(e^2, reject_px^2) on the corners of at most max_score_tags tags
        spread over the list: O(N), not O(N^2).
        """
        p, X, U, Wt = self.params, fr.X, fr.U, fr.Wt
        n_u = len(fr.usable)
        c2 = p.reject_px**2
        if n_u > p.max_score_tags:
            cols = self._score_cols(n_u)
            d_sub = self._sq_err(hyp, X[cols], U[cols], None if Wt is None else Wt[cols])
            score = np.minimum(d_sub, c2).sum(axis=1)
            best = int(np.argmin(score))
            d_best = self._sq_err(hyp[best : best + 1], X, U, Wt)[0]
        else:
            d_all = self._sq_err(hyp, X, U, Wt)
            score = np.minimum(d_all, c2).sum(axis=1)
            best = int(np.argmin(score))
            d_best = d_all[best]
        return score, best, d_best

    def _score_cols(self, n_u: int) -> NDArray[np.intp]:
        """The corner columns of the max_score_tags tags spread over n_u (cached per n_u)."""
        cols = self._cols.get(n_u)
        if cols is None:
            st = np.unique(np.linspace(0, n_u - 1, self.params.max_score_tags).round().astype(int))
            cols = (st[:, None] * 4 + np.arange(4)).reshape(-1)
            if len(self._cols) < 1024:
                self._cols[n_u] = cols
        return cols

    def _sq_err(self, hyp: F64, X: F64, U: F64, W: F64 | None) -> F64:
        """Squared reprojection errors (H, M) of each hypothesis, inf behind the camera (compiled loop)."""
        proj = self.proj
        assert proj is not None
        return pnp_kernel.sq_errors(hyp, X, U, W, proj.fx, proj.fy, proj.cx, proj.cy)

    def _refine(self, fr: _Frame, T0: F64, d_best: F64) -> tuple[F64, F64, F64, F64, bool]:
        """Step 2: refinement on all usable corners from the best hypothesis T0.

        Fast path: unless T0 already shows gross outliers, plain least squares; if every
        corner then fits within reject_px there is nothing to reject and no robust stage
        runs (ls_done). Returns (R, t, residuals, X_C, ls_done).
        """
        p, proj, X, U, Wt = self.params, self.proj, fr.X, fr.U, fr.Wt
        assert proj is not None
        c2 = p.reject_px**2
        e2_best = np.minimum(d_best, c2)
        R0, t0v = T0[:3, :3], T0[:3, 3]
        r = None
        ls_done = False
        gross2 = (10.0 * p.reject_px) ** 2
        e2_full = e2_best if float(e2_best.max()) < c2 else np.minimum(d_best, gross2)
        if float(e2_full.max()) < gross2:
            R, t, r, Xc_fin = solve_pose(proj, R0, t0v, X, U, max_iter=p.max_iter, W=Wt)
            ls_done = float((r * r).sum(axis=1).max()) < c2
            if not ls_done:
                r = None
        if r is None:
            R, t, r, Xc_fin = solve_pose(
                proj,
                R0,
                t0v,
                X,
                U,
                loss=p.robust_loss,
                scale=p.robust_scale_px,
                max_iter=min(4, p.max_iter),
                W=Wt,
            )
        return R, t, r, Xc_fin, ls_done

    def _reject(
        self, fr: _Frame, R: F64, t: F64, r: F64, Xc_fin: F64
    ) -> tuple[NDArray[np.bool_], dict[int, str], F64, F64, F64]:
        """Step 3: rejection, (inlier mask, reason per dropped index, R, t, residuals).

        A tag whose worst corner stays beyond reject_px is dropped, and the rest re-solved
        robustly after each drop.
        """
        p, proj, X, U, Wt = self.params, self.proj, fr.X, fr.U, fr.Wt
        assert proj is not None
        n_u = len(fr.usable)
        inl = np.ones(n_u, dtype=bool)
        reasons: dict[int, str] = {}
        front = (Xc_fin[:, 2] > 1e-6).reshape(n_u, 4).all(axis=1)
        for _ in range(n_u):
            s = np.sqrt((r * r).sum(axis=1)).reshape(n_u, 4)
            worst = np.where(front, s.max(axis=1), np.inf)
            bad = inl & (worst > p.reject_px)
            if not bad.any():
                break
            if bad.sum() >= inl.sum():
                for i in np.nonzero(bad)[0].tolist():
                    reasons[i] = self._reason(s[i], p.reject_px)
                inl[:] = False
                break
            # gross offenders all at once, marginal ones one at a time (worst first):
            # one bad tag can drag good ones a little off before it is removed
            gross = bad & (worst > 3.0 * p.reject_px)
            drop = (
                np.nonzero(gross)[0].tolist() if gross.any() else [int(np.argmax(np.where(bad, worst, -1.0)))]
            )
            for i in drop:
                reasons[int(i)] = self._reason(s[i], p.reject_px)
                inl[i] = False
            sel = np.repeat(inl, 4)
            R, t, _, _ = solve_pose(
                proj, R, t, X[sel], U[sel], loss=p.robust_loss, scale=p.robust_scale_px,
                max_iter=p.max_iter, W=None if Wt is None else Wt[sel],
            )  # fmt: skip
            r, Xc_all = proj.residuals(R, t, X, U, Wt)
            front = (Xc_all[:, 2] > 1e-6).reshape(n_u, 4).all(axis=1)
        return inl, reasons, R, t, r

    def _solve_inliers(
        self, fr: _Frame, inl: NDArray[np.bool_], R: F64, t: F64, r_done: tuple[F64, F64] | None
    ) -> _Solution:
        """Step 3, end: the inliers re-solved with plain least squares (r_done: already so, (r, X_C))."""
        if inl.all():
            Xi, Ui, Wi = fr.X, fr.U, fr.Wt
        else:
            sel = np.repeat(inl, 4)
            Xi, Ui = fr.X[sel], fr.U[sel]
            Wi = None if fr.Wt is None else fr.Wt[sel]
        if r_done is not None:
            r_in, Xc = r_done  # the fast path's least squares is already the final solution
        else:
            assert self.proj is not None
            R, t, r_in, Xc = solve_pose(self.proj, R, t, Xi, Ui, max_iter=self.params.max_iter, W=Wi)
        return _Solution(inl, R, t, r_in, Xi, Ui, Wi, Xc)

    def _disambiguate(self, fr: _Frame, sol: _Solution, hyp: F64, score: F64) -> int | None:
        """Step 5: ambiguity with one or two inlier tags; the quality cap, or None for no pose.

        The best alternative hypothesis is refined too; if it fits comparably the previous
        pose decides (cap 30) or, without one, there is no pose. ``sol`` becomes the chosen
        solution.
        """
        n_in = int(sol.inl.sum())
        if n_in > 2:
            return 100
        p, proj, prev = self.params, self.proj, fr.prev
        assert proj is not None
        quality_cap = 100
        R, Xi, Ui, Wi = sol.R, sol.Xi, sol.Ui, sol.Wi
        rms = float(np.sqrt(np.mean((sol.r * sol.r).sum(axis=1))))
        alt = None
        for h in np.argsort(score):
            if rotation_angle(hyp[h, :3, :3], R) > np.radians(5):
                alt = h
                break
        # a lone tag whose own IPPE solutions fit about equally well is ambiguous even
        # when both refine to nearby minima (the rotation is then poorly determined)
        lone = int(np.nonzero(sol.inl)[0][0]) if n_in == 1 else None
        ambiguous = lone is not None and float(fr.obs.ambiguity[fr.usable[lone]]) > p.ambiguity_ratio_max
        if ambiguous and prev is not None:
            assert lone is not None
            quality_cap = 30
            self.last_flags.append("ambiguity_resolved_by_prior")
            # both solutions of the lone tag, the one nearer the previous rotation wins
            sols = fr.obs.T_CA[fr.usable[lone]] @ fr.T_AW[lone]
            k = int(np.argmin([rotation_angle(prev[1], T[:3, :3]) for T in sols]))
            sol.R, sol.t, sol.r, sol.Xc = solve_pose(
                proj, sols[k, :3, :3], sols[k, :3, 3], Xi, Ui, loss="none", max_iter=p.max_iter, W=Wi
            )
            alt = None
        if alt is not None and not ambiguous:
            Ra, ta, ra, Xca = solve_pose(
                proj, hyp[alt, :3, :3], hyp[alt, :3, 3], Xi, Ui, loss="none", max_iter=p.max_iter, W=Wi
            )
            rms_a = float(np.sqrt(np.mean((ra * ra).sum(axis=1))))
            if rotation_angle(Ra, R) > np.radians(5) and rms / max(rms_a, 1e-12) > p.ambiguity_ratio_max:
                ambiguous = True
                if prev is not None:
                    if rotation_angle(prev[1], Ra) < rotation_angle(prev[1], R):
                        sol.R, sol.t, sol.r, sol.Xc = Ra, ta, ra, Xca
                    quality_cap = 30
                    self.last_flags.append("ambiguity_resolved_by_prior")
        if ambiguous and prev is None:
            for i in np.nonzero(sol.inl)[0].tolist():
                c = fr.by_id.get(fr.ids_u[i])
                if c is not None:
                    c.reason = "multitag: ambiguous (two poses fit), no previous pose"
            self.last_flags.append("ambiguous_no_prior")
            fr.out.n_used = 0
            return None
        return quality_cap

    def _covariance(self, sol: _Solution) -> tuple[F64, F64, F64]:
        """Step 4: (J^T J)^-1 sigma_px^2 of (dt, dθ) -> cov of (p_WB, φ_W); returns (p, q, cov) of T_WB."""
        assert self.proj is not None
        R, t = sol.R, sol.t
        H = normal_matrix(self.proj, sol.Xc, sol.Wi)
        ok, H_inv = cv2.invert(H, flags=cv2.DECOMP_LU)
        cov_d = H_inv * self.params.sigma_px**2 if ok else np.eye(6)
        RT = R.T
        A = np.zeros((6, 6))
        A[:3, :3] = -RT
        A[:3, 3:] = np.dot(RT, self._skew_pCB)
        A[3:, 3:] = -RT
        cov = np.dot(np.dot(A, cov_d), A.T)
        if int(sol.inl.sum()) == 1:
            # a lone tag pins its rotation poorly and the linearisation is optimistic there
            # (errors of several linear sigmas seen in tests): report 3x the sigma
            cov *= 9.0
        # T_WB = T_WC T_CB with T_WC = (R^T, -R^T t)
        p_WB = np.dot(RT, self.T_CB[:3, 3] - t)
        return p_WB, rot_to_quat(np.dot(RT, self.T_CB[:3, :3])), cov

    def _publish(self, fr: _Frame, sol: _Solution, quality_cap: int, touched: bool) -> None:
        """Step 6: the jump gate, the temporal stage, quality; fills ``fr.out``."""
        p, flags, out = self.params, self.last_flags, fr.out
        pos, q, cov = self._covariance(sol)
        n_in = int(sol.inl.sum())
        verdicts = self._verdicts(fr, sol)
        inliers = {fr.ids_u[i] for i in np.nonzero(sol.inl)[0].tolist()}
        against = {tid for tid, agrees in verdicts.items() if not agrees} - inliers
        verdict = self.gate.check(fr.stamp, pos, q, tags=inliers, against=against, ekf=fr.ekf)
        if verdict in ("held", "consensus"):
            why = HELD if verdict == "held" else NO_CONSENSUS.format(n=n_in, against=len(against))
            for cand in out.candidates:
                cand.inlier, cand.reason = False, why
            flags.append("jump_held" if verdict == "held" else "no_consensus")
            return
        if verdict == "reset":
            self.fir.reset()
            self.cv.reset()
            flags.append("reset")
        contested = self._contested_start(verdicts, n_in, cov)
        self.prev = (fr.stamp, sol.R.copy(), sol.t.copy())
        self._judge(verdicts)
        self._relearn(fr, sol, verdicts, pos, cov)
        if p.temporal == "fir":
            pos, q = self.fir.push(fr.stamp, pos, q)
        elif p.temporal == "cv":
            pos, cpos = self.cv.update(fr.stamp, pos, cov[:3, :3])
            cov[:3, :3] = cpos
            cov[:3, 3:] = 0.0
            cov[3:, :3] = 0.0
        rf = sol.r.reshape(-1)
        rms = math.sqrt(float(np.dot(rf, rf)) / len(sol.r))
        qual = 100.0 * min(1.0, 4 * n_in / 12.0) * min(1.0, 2.0 * p.sigma_px / max(rms, 2.0 * p.sigma_px))
        if touched:  # (otherwise no candidate was touched; with duplicate ids one may have been)
            for i in np.nonzero(sol.inl)[0].tolist():
                c = fr.by_id.get(fr.ids_u[i])
                if c is not None:
                    c.inlier, c.reason = True, ""
        if fr.learned:
            self._relearned_reasons(fr, sol)
        if contested is not None:
            why = CONTESTED.format(sigma=contested * 100, limit=p.contested_start_sigma_m * 100)
            for cand in out.candidates:
                cand.inlier, cand.reason = False, why
            flags.append("contested_start")
            return
        out.valid = True
        out.p, out.q, out.cov = pos, q, cov
        out.n_used = n_in
        if n_in == 1:
            quality_cap = min(quality_cap, 30)
        out.quality = max(1, min(100, round(min(qual, quality_cap))))

    def _contested_start(self, verdicts: dict[int, bool], n_in: int, cov: F64) -> float | None:
        """Step 6, end: the position sigma (m) of an accepted frame to hold as a contested start, or None.

        Without a motion prior the start-up consensus lets the majority of the tags in view
        begin the track, but a tag that contradicts them may be the one that carried the pose
        (TagSLAM test 1: the best-seen fisheye tag, moved; the others alone are 5-15 cm off
        where their sigma is 2-97 cm). Nothing flies on the pose at start-up, so such a track
        publishes nothing until one frame is precise (largest position sigma <= the limit) or
        two or more tags agree and none contradicts them; the track, the quarantine and the
        re-learning run on meanwhile. A track begun without a contradicting tag, or one that
        has published, is never held here: mid-flight a held pose costs more than a pose its
        covariance describes.
        """
        if not (self.gate.started or self._contested):  # the usual frame: a track that has published
            return None
        limit = self.params.contested_start_sigma_m
        against = {tid for tid, agrees in verdicts.items() if not agrees}  # (a print of a duplicated id too)
        if self.gate.started:
            self._contested = bool(against) and limit > 0 and self.gate.enabled
            self._contested_logged = False
        if not self._contested:
            return None
        sigma = math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov[:3, :3])[-1])))
        if sigma > limit and (against or n_in < 2):
            if not self._contested_logged:
                self.last_events.append(
                    f"multitag: track started beside tag(s) {sorted(against)} that contradict it, "
                    f"position sigma {sigma * 100:.1f} cm: no pose until a frame's is <= {limit * 100:.1f} cm "
                    "or two or more tags agree and none contradicts them"
                )
            self._contested_logged = True
            return sigma
        self._contested = False
        return None

    def _verdicts(self, fr: _Frame, sol: _Solution) -> dict[int, bool]:
        """Every tag in view (quarantined ones too) against the pose: tag id -> agrees.

        A tag agrees when all its corners fit within reject_px and disagrees when none does
        (one corner off is an occlusion, no verdict); an id seen twice disagrees if either does.
        """
        if (
            self.proj is None
            or len(fr.finite) == 0
            or (self.consistency.after <= 0 and not self.gate.enabled)
        ):
            return {}
        s = self._corner_errors(fr, fr.finite, sol)
        thr = self.params.reject_px
        worst, best = s.max(axis=1), s.min(axis=1)
        ids = fr.obs.ids[fr.finite]
        verdicts: dict[int, bool] = {}
        if not bool((best > thr).any()):  # the usual case: no tag disagrees
            verdicts = dict.fromkeys(ids[worst <= thr].tolist(), True)
        else:
            for tid, w, b in zip(ids.tolist(), worst.tolist(), best.tolist(), strict=True):
                if b > thr:
                    verdicts[tid] = False
                elif w <= thr:
                    verdicts[tid] = verdicts.get(tid, True)
        return verdicts

    def _relearn(self, fr: _Frame, sol: _Solution, verdicts: dict[int, bool], p_WB: F64, cov: F64) -> None:
        """Step 8: each quarantined tag seen beside enough trusted tags is a sample of where it is.

        A tag that fits its place gets no sample and its run restarts (relearn.py). An id
        seen twice (two prints) gives a sample of the print that misses when the other one
        fits; its learned place is then a second place of the id (:meth:`_place_of`).
        """
        rl = self.relearner
        held = self.consistency.quarantined
        if not (rl.enabled and held) or int(sol.inl.sum()) < rl.min_tags:
            return
        ids = fr.obs.ids[fr.finite].tolist()
        s = self._corner_errors(fr, fr.finite, sol)
        thr = self.params.reject_px
        for j, (row, tid) in enumerate(zip(fr.finite.tolist(), ids, strict=True)):
            if tid not in held:
                continue
            if ids.count(tid) > 1:  # two prints: sample the one that misses, if the other fits
                mine = [k for k, t in enumerate(ids) if t == tid]
                fits = [k for k in mine if s[k].max() <= thr]
                if not (len(fits) == len(mine) - 1 and j not in fits and s[j].min() > thr):
                    continue
                self._twice.add(tid)
            elif verdicts.get(tid) is not False:
                rl.forget(tid)
                self._twice.discard(tid)
                continue
            learned = rl.add(tid, self._sample(fr, row, sol, p_WB, cov))
            if learned is not None:
                self._readmit(tid, learned, fr.obs.T_WA[row])

    def _sample(self, fr: _Frame, row: int, sol: _Solution, p_WB: F64, cov: F64) -> Sample:
        """T_WA seen = T_WC · T_CA and its position covariance (the pose's + the tag's own, relearn.py)."""
        assert self.proj is not None
        T_CA = fr.obs.T_CA[row, 0]
        R_WC = sol.R.T
        T_WC = np.eye(4)
        T_WC[:3, :3], T_WC[:3, 3] = R_WC, -R_WC @ sol.t
        T_WA = T_WC @ T_CA
        A = np.hstack([np.eye(3), -skew(T_WA[:3, 3] - p_WB)])  # lever arm of the pose's rotation
        cov_pose = A @ cov @ A.T
        T_CA_place = T_CA @ fr.T_AW_all[row]  # corners: current place -> tag frame -> camera at T_CA
        Xc = fr.obs.corners_world[row] @ T_CA_place[:3, :3].T + T_CA_place[:3, 3]
        H = normal_matrix(self.proj, Xc, self._raw_metric(fr.obs.corners_undist[row]))
        ok, H_inv = cv2.invert(H, flags=cv2.DECOMP_LU)
        cov_d = H_inv * self.params.sigma_px**2 if ok else np.eye(6)
        B = np.hstack([np.eye(3), -skew(T_CA[:3, 3])])
        cov_tag = R_WC @ (B @ cov_d @ B.T) @ R_WC.T
        return Sample(T_WA, cov_pose + cov_tag)

    def _readmit(self, tid: int, learned: Learned, old: F64) -> None:
        """Re-admit ``tid`` at its learned place: flag, one log line naming the old and new place."""
        second = tid in self._twice
        self.places[tid] = [old, learned.T_WA] if second else [learned.T_WA]
        self._twice.discard(tid)
        self.consistency.readmit(tid)
        self.last_flags.append("tag_relearned")
        a, b = old[:3, 3], learned.T_WA[:3, 3]
        where = "a second print at {} besides {}" if second else "at {} instead of {}"
        self.last_events.append(
            f"tag {tid} re-learned: {where.format(_xyz(b), _xyz(a))} ({float(np.linalg.norm(b - a)):.2f} m away), "
            f"from {learned.n} frames that agree (sigma {learned.sigma_m * 100:.1f} cm, worst Mahalanobis^2 "
            f"{learned.worst_chi2:.1f}); rejoins there"
        )

    def _relearned_reasons(self, fr: _Frame, sol: _Solution) -> None:
        """The candidate reason of each inlier detection solved at a re-learned place."""
        with_pose = np.nonzero(fr.obs.has_pose)[0].tolist()  # (candidates: one per row with a pose)
        inlier_rows = set(fr.usable[sol.inl].tolist())
        for row, T in fr.learned.items():
            if row in inlier_rows and row in with_pose:
                a = self.cache.T_WA[fr.obs.rows[row]][:3, 3]
                b = T[:3, 3]
                c = fr.out.candidates[with_pose.index(row)]
                c.reason = f"{RELEARNED} {_xyz(b)} ({float(np.linalg.norm(b - a)):.2f} m from the map)"

    def _judge(self, verdicts: dict[int, bool]) -> None:
        """Step 7: the accepted pose's verdicts feed the per-tag consistency (quarantine.py)."""
        for line in self.consistency.judge(verdicts):
            self.last_events.append(line)
            self.last_flags.append("tag_quarantined" if "quarantined" in line else "tag_rejoined")

    @staticmethod
    def _reason(s: F64, thr: float) -> str:
        off = s > thr
        if off.sum() == 1:
            k = int(np.argmax(s))
            return f"multitag: corner {k} off by {s[k]:.1f} px (> {thr:g}): occluded or displaced corner"
        return f"multitag: corners {s.mean():.1f} px from the joint pose (> {thr:g}): misdecoded id or wrong map entry"


def _xyz(p: F64) -> str:
    return f"[{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}]"


ESTIMATOR = MultiTagEstimator
