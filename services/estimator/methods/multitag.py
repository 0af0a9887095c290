"""``multitag``: one pose from all corners of all tags at once (joint PnP over the map).

1. Hypotheses: both IPPE solutions T_CA of every tag, as T_CW = T_CA · inv(T_WA), plus
   the previous pose when it is recent; each is scored by a truncated squared
   reprojection error over the corners of ALL tags (min(r^2, reject_px^2)), so a wrong
   hypothesis or a misdecoded tag cannot win by being consistent with itself alone.
2. Refinement: Levenberg-Marquardt on the 6 parameters of T_CW (left perturbation
   X_C' = exp([dθ]) X_C + dt), analytic Jacobian, robust loss (Huber or Cauchy, IRLS).
3. Rejection: a tag whose worst corner stays more than ``reject_px`` from the joint
   solution is rejected with a reason (one corner off: occluded or displaced corner;
   all corners off: misdecoded id or wrong map entry); the inliers are re-solved with
   plain least squares (the maximum-likelihood estimate under Gaussian corner noise).
4. Covariance: (J^T J)^-1 sigma_px^2 for (dt, dθ), propagated to (x, y, z, rx, ry, rz)
   of T_WB (rotation as small angles about the map axes).
5. Ambiguity: with one or two inlier tags the best alternative hypothesis is refined too;
   if its error is comparable (ratio above ambiguity_ratio_max) the previous pose decides
   (quality capped at 30) or, without one, no pose is published.
6. The jump gate (jumpgate.py: a jump is held until confirmed; reset_counter counts
   re-initialisations and confirmed jumps), then the optional temporal stage
   (``temporal: fir | cv``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from services.estimator.config import Params
from services.estimator.core import (
    MapCache,
    PoseOut,
    candidates_of,
    observations,
    rot_to_quat1,
    vision_pose,
)
from services.estimator.fir import Fir
from services.estimator.jumpgate import jump_gate
from tagvio.camera_model import CameraModel
from tagvio.geometry import invert
from tagvio.tagmap import TagMap
from tagvio.tagpose import corner_poses

F64 = NDArray[np.float64]
NAME = "multitag"


def exp_so3(w: F64) -> F64:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = float(np.sqrt(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(th) / th) * K + ((1 - np.cos(th)) / (th * th)) * (K @ K)


def skew(v: F64) -> F64:
    """3x3 cross-product matrix [v]x."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class Projector:
    """Pinhole projection in the (undistorted) K, residuals and the analytic Jacobian."""

    def __init__(self, K: F64) -> None:
        self.fx, self.fy = float(K[0, 0]), float(K[1, 1])
        self.cx, self.cy = float(K[0, 2]), float(K[1, 2])

    def residuals(self, R: F64, t: F64, X: F64, U: F64, W: F64 | None = None) -> tuple[F64, F64]:
        """(r (M, 2) = projection - observation in px (whitened by W), X_C (M, 3))."""
        Xc = X @ R.T + t
        z = Xc[:, 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        r = np.empty((len(X), 2))
        r[:, 0] = self.fx * Xc[:, 0] / zs + self.cx - U[:, 0]
        r[:, 1] = self.fy * Xc[:, 1] / zs + self.cy - U[:, 1]
        if W is not None:
            r = np.einsum("mij,mj->mi", W, r)
        return r, Xc

    def jacobian(self, Xc: F64, W: F64 | None = None) -> F64:
        """D r / d (dt, dθ): (M, 2, 6)."""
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

    def jacobian_into(self, Xc: F64, out: F64, W: F64 | None = None) -> None:
        """:meth:`jacobian` written into ``out[:, :, :6]`` (``out`` (M, 2, >=6), reused by the caller).

        Same entries in normalised coordinates (xn = x/z, yn = y/z), each written in place:
        u row (fx/z, 0, -fx xn/z, -fx xn yn, fx (1 + xn^2), -fx yn), v row
        (0, fy/z, -fy yn/z, -fy (1 + yn^2), fy xn yn, fy xn).
        """
        J = out if W is None else np.empty((len(Xc), 2, 6))
        x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        fx, fy = self.fx, self.fy
        mul = np.multiply
        iz = 1.0 / z
        xn = x * iz
        yn = y * iz
        J[:, 0, 1] = 0.0
        J[:, 1, 0] = 0.0
        mul(iz, fx, out=J[:, 0, 0])
        mul(iz, fy, out=J[:, 1, 1])
        u = xn * -fx
        mul(u, iz, out=J[:, 0, 2])
        mul(u, yn, out=J[:, 0, 3])
        mul(u, xn, out=J[:, 0, 4])
        np.subtract(fx, J[:, 0, 4], out=J[:, 0, 4])
        mul(yn, -fx, out=J[:, 0, 5])
        v = yn * -fy
        mul(v, iz, out=J[:, 1, 2])
        mul(v, yn, out=J[:, 1, 3])
        np.subtract(J[:, 1, 3], fy, out=J[:, 1, 3])
        mul(xn, fy, out=J[:, 1, 5])
        mul(J[:, 1, 5], yn, out=J[:, 1, 4])
        if W is not None:
            out[:, :, :6] = np.einsum("mij,mjk->mik", W, J)


def _rho_w(s: F64, loss: str, k: float) -> tuple[F64, F64]:
    """Robust cost rho(s) and IRLS weight w(s) of corner residual norms s."""
    if loss == "huber":
        quad = s <= k
        rho = np.where(quad, 0.5 * s * s, k * (s - 0.5 * k))
        w = np.where(quad, 1.0, k / np.maximum(s, 1e-12))
    elif loss == "cauchy":
        u = (s / k) ** 2
        rho = 0.5 * k * k * np.log1p(u)
        w = 1.0 / (1.0 + u)
    else:
        rho, w = 0.5 * s * s, np.ones_like(s)
    return rho, w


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
) -> tuple[F64, F64, F64]:
    """Levenberg-Marquardt refinement of T_CW (R, t) on world points X and pixels U.

    ``W`` (M, 2, 2), optional: per-corner d(raw px)/d(undistorted px), so that residuals and
    the loss are measured in raw image pixels, where the corner noise lives.

    Points behind the camera get zero weight and a constant penalty (they cannot pull the
    solution, and a step that moves more points behind costs more). Returns (R, t, r)
    with r the final residuals (M, 2).
    """
    R, t, r, _ = _lm(proj, R, t, X, U, loss, scale, max_iter, W)
    return R, t, r


def _lm(
    proj: Projector, R: F64, t: F64, X: F64, U: F64, loss: str, scale: float, max_iter: int, W: F64 | None
) -> tuple[F64, F64, F64, F64]:
    """:func:`solve_pose`, also returning X_C (M, 3) at the solution.

    Component-major layout inside (X_C as (3, M), residuals (2, M), the Jacobian with the
    residuals as one (7, 2M) buffer reused across iterations): every elementwise op runs on
    contiguous rows, one matrix product gives both J^T J and J^T r, the normalised
    coordinates of the evaluation are reused by the Jacobian. 6x6 solve by OpenCV's LU (no
    LAPACK dispatch), exp map by cv2.Rodrigues. Returned r (M, 2) and X_C (M, 3) are views.
    """
    big = 1e4 * scale
    plain = loss == "none"
    M = len(X)
    fx, fy = proj.fx, proj.fy
    XT = np.ascontiguousarray(X.T)
    f2c = np.array([[fx], [fy]])
    c2u = np.array([[proj.cx], [proj.cy]]) - U.T  # r = f * (x, y) / z + c - u
    WT = None if W is None else np.ascontiguousarray(W.transpose(1, 2, 0))  # (2, 2, M)

    def evaluate(R: F64, t: F64) -> tuple[F64, F64, F64, F64 | None, float]:
        Xc = np.dot(R, XT)
        Xc += t[:, None]
        z = Xc[2]
        front = z > 1e-6
        all_front = bool(front.all())
        nrm = Xc[:2] / (z if all_front else np.where(z > 1e-9, z, 1e-9))
        r = nrm * f2c
        r += c2u
        if WT is not None:
            r = np.stack([WT[0, 0] * r[0] + WT[0, 1] * r[1], WT[1, 0] * r[0] + WT[1, 1] * r[1]])
        if plain and all_front:  # the common case: no weights at all
            rf = r.reshape(-1)
            return r, Xc, nrm, None, 0.5 * float(np.dot(rf, rf))
        s = np.sqrt(r[0] * r[0] + r[1] * r[1])
        s = np.where(front, s, big)
        rho, w = _rho_w(s, loss, scale)
        w = np.where(front, w, 0.0)
        return r, Xc, nrm, w, float(rho.sum())

    buf = np.empty((7, 2, M))  # J^T rows (dt, dθ) x (u, v) x corners, then r
    buf[1, 0] = 0.0
    buf[0, 1] = 0.0
    Jw = None if W is None else np.empty((6, 2, M))
    if Jw is not None:
        Jw[1, 0] = 0.0
        Jw[0, 1] = 0.0
    r, Xc, nrm, w, cost = evaluate(R, t)
    lam = 1e-6
    for _ in range(max_iter):
        if w is not None and (w > 0).sum() < 3:
            break
        # Jacobian of (u, v) w.r.t. (dt, dθ) in normalised coordinates (see Projector.jacobian)
        z = Xc[2]
        if w is None:
            xn, yn = nrm[0], nrm[1]
        else:
            z = np.where(z > 1e-6, z, 1.0)  # points behind: weight 0, any finite row will do
            xn, yn = Xc[0] / z, Xc[1] / z
        _fill_jt(buf if Jw is None else Jw, xn, yn, 1.0 / z, fx, fy)
        if Jw is not None:  # whitened: W (2x2 per corner) @ J
            buf[:6, 0] = WT[0, 0] * Jw[:, 0] + WT[0, 1] * Jw[:, 1]
            buf[:6, 1] = WT[1, 0] * Jw[:, 0] + WT[1, 1] * Jw[:, 1]
        buf[6] = r
        Jr = buf.reshape(7, -1)
        HG = np.dot(Jr, Jr.T) if w is None else np.dot(Jr * np.concatenate([w, w]), Jr.T)
        H = HG[:6, :6]
        g = HG[:6, 6:7]
        dH = H.diagonal() + 1e-12
        step_ok = False
        for _attempt in range(4):  # at the optimum no step helps: give up fast
            A = H + np.diag(lam * dH)
            ok, d = cv2.solve(A, g)
            if not ok:
                lam *= 10
                continue
            d = -d.reshape(6)
            dR = cv2.Rodrigues(d[3:])[0]
            R2 = np.dot(dR, R)
            t2 = np.dot(dR, t) + d[:3]
            r2, Xc2, nrm2, w2, cost2 = evaluate(R2, t2)
            if cost2 <= cost:
                step_ok = True
                break
            # at the optimum (the model promises less than the convergence tolerance, or the
            # step is below the step tolerance) rounding makes every step "fail": stop now
            # instead of retrying with larger damping (those retries cannot move the pose)
            pred = -(float(np.dot(g[:, 0], d)) + 0.5 * float(d @ H @ d))
            if pred <= 1e-8 * max(cost, 1e-30) or float(np.abs(d).max()) < 1e-7:
                break
            lam *= 10
        if not step_ok:
            break
        done = cost - cost2 <= 1e-8 * max(cost, 1e-30) or float(np.abs(d).max()) < 1e-7
        R, t, r, Xc, nrm, w, cost = R2, t2, r2, Xc2, nrm2, w2, cost2
        lam = max(lam * 0.1, 1e-9)
        if done:
            break
    return R, t, r.T, Xc.T


def _fill_jt(J: F64, xn: F64, yn: F64, iz: F64, fx: float, fy: float) -> None:
    """Rows J[k, 0 | 1] (k = dt, dθ) of the pinhole Jacobian, written in place (J[1, 0] = J[0, 1] = 0 preset)."""
    mul = np.multiply
    mul(iz, fx, out=J[0, 0])
    mul(iz, fy, out=J[1, 1])
    u = xn * -fx
    mul(u, iz, out=J[2, 0])
    mul(u, yn, out=J[3, 0])
    mul(u, xn, out=J[4, 0])
    np.subtract(fx, J[4, 0], out=J[4, 0])
    mul(yn, -fx, out=J[5, 0])
    v = yn * -fy
    mul(v, iz, out=J[2, 1])
    mul(v, yn, out=J[3, 1])
    np.subtract(J[3, 1], fy, out=J[3, 1])
    mul(xn, fy, out=J[5, 1])
    mul(J[5, 1], yn, out=J[4, 1])


def normal_matrix(proj: Projector, Xc: F64, W: F64 | None = None) -> F64:
    """J^T J (6, 6) of the residuals at camera-frame points Xc (M, 3) (J as :meth:`Projector.jacobian`)."""
    XcT = np.ascontiguousarray(Xc.T)
    M = len(Xc)
    iz = 1.0 / XcT[2]
    J = np.empty((6, 2, M))
    J[1, 0] = 0.0
    J[0, 1] = 0.0
    _fill_jt(J, XcT[0] * iz, XcT[1] * iz, iz, proj.fx, proj.fy)
    if W is not None:
        WT = W.transpose(1, 2, 0)
        J = np.stack(
            [WT[0, 0] * J[:, 0] + WT[0, 1] * J[:, 1], WT[1, 0] * J[:, 0] + WT[1, 1] * J[:, 1]], axis=1
        )
    Jf = J.reshape(6, -1)
    return np.dot(Jf, Jf.T)


def _orthonormal(R: F64) -> F64:
    U, _, Vt = np.linalg.svd(R)
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:
        Rn = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return Rn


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
        self._metric_cam: tuple[CameraModel, bool] | None = None  # (camera, raw metric needed)
        self._skew_pCB = skew(self.T_CB[:3, 3])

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
        """One VisionPose from one Detections message (ekf is not used by this method)."""
        t0 = time.perf_counter()
        flags: list[str] = []
        self.last_flags = flags
        stamp = int(det.get("stamp_ns", 0))
        det = self._fill_poses(det)
        obs = observations(det, self.cache, self.T_CB)
        cands = candidates_of(obs)
        out = PoseOut(n_tags=obs.n_tags, candidates=cands)
        by_id = {c.id: c for c in cands}

        def finish(out: PoseOut) -> dict[str, Any]:
            return vision_pose(
                det,
                self.name,
                out,
                reset_counter=self.gate.reset_counter,
                compute_ms=(time.perf_counter() - t0) * 1e3,
            )

        usable = (
            np.nonzero(np.isfinite(obs.corners_undist).all(axis=(1, 2)))[0] if len(obs) else np.zeros(0, int)
        )
        if self.proj is None:
            for c in cands:
                c.inlier, c.reason = False, "multitag: no camera model yet"
            flags.append("no_camera")
            return finish(out)
        if len(usable) == 0:
            return finish(out)
        p = self.params
        proj = self.proj
        n_u = len(usable)
        if n_u == len(obs):  # the usual case: every map tag came with its corners
            X = obs.corners_world.reshape(-1, 3)
            U = obs.corners_undist.reshape(-1, 2)
        else:
            X = obs.corners_world[usable].reshape(-1, 3)
            U = obs.corners_undist[usable].reshape(-1, 2)
        ids_u = obs.ids[usable].tolist()
        Wt = self._raw_metric(U)

        # 1. hypotheses: T_CW = T_CA · inv(T_WA) for both IPPE solutions of the tags that
        # look largest (their single-tag poses are the best determined), scored on the
        # corners of at most max_score_tags tags spread over the list: O(N), not O(N^2)
        has = np.isfinite(obs.errs[usable])  # (n, 2)
        T_AW = self.cache.T_AW[obs.rows[usable]]
        if n_u > p.max_hypothesis_tags:
            c = obs.corners_undist[usable]
            d1, d2 = c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]
            area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
            src = np.sort(np.argsort(-area, kind="stable")[: p.max_hypothesis_tags])
        else:
            src = np.arange(n_u)
        hyp = (obs.T_CA[usable[src]] @ T_AW[src][:, None]).reshape(-1, 4, 4)[has[src].reshape(-1)]
        prev = self._fresh_prev(stamp)
        if prev is not None:
            Tp = np.eye(4)
            Tp[:3, :3], Tp[:3, 3] = prev[1], prev[2]
            hyp = np.concatenate([hyp, Tp[None]])
        if len(hyp) == 0:
            return finish(out)
        c2 = p.reject_px**2

        f2c = np.array([[proj.fx], [proj.fy]])
        c2c = np.array([[proj.cx], [proj.cy]])

        def sq_err(hyp: F64, X: F64, U: F64, W: F64 | None) -> F64:
            """Squared reprojection errors (H, M) of each hypothesis, inf behind the camera."""
            Xc = np.matmul(hyp[:, :3, :3], X.T) + hyp[:, :3, 3:4]  # (H, 3, M)
            z = Xc[:, 2]
            ok = z > 1e-9
            all_ok = bool(ok.all())
            zs = z if all_ok else np.where(ok, z, 1e-9)
            P = Xc[:, :2] / zs[:, None]
            P *= f2c
            P += c2c - U.T
            if W is not None:
                du, dv = P[:, 0], P[:, 1]
                P = np.stack([W[:, 0, 0] * du + W[:, 0, 1] * dv, W[:, 1, 0] * du + W[:, 1, 1] * dv], axis=1)
            P *= P
            d = P[:, 0] + P[:, 1]
            return d if all_ok else np.where(ok, d, np.inf)

        # truncated scores min(e^2, reject_px^2); the best hypothesis' raw errors kept
        if n_u > p.max_score_tags:
            st = np.unique(np.linspace(0, n_u - 1, p.max_score_tags).round().astype(int))
            cols = (st[:, None] * 4 + np.arange(4)).reshape(-1)
            d_sub = sq_err(hyp, X[cols], U[cols], None if Wt is None else Wt[cols])
            score = np.minimum(d_sub, c2).sum(axis=1)
            best = int(np.argmin(score))
            d_best = sq_err(hyp[best : best + 1], X, U, Wt)[0]
        else:
            d_all = sq_err(hyp, X, U, Wt)
            score = np.minimum(d_all, c2).sum(axis=1)
            best = int(np.argmin(score))
            d_best = d_all[best]
        e2_best = np.minimum(d_best, c2)
        R0, t0v = hyp[best, :3, :3], hyp[best, :3, 3]

        # 2. refinement on all usable corners. Fast path: unless the best hypothesis already
        # shows gross outliers, plain least squares from it; if every corner then fits within
        # reject_px there is nothing to reject and no robust stage runs.
        r = None
        ls_done = False
        gross2 = (10.0 * p.reject_px) ** 2
        e2_full = e2_best if float(e2_best.max()) < c2 else np.minimum(d_best, gross2)
        if float(e2_full.max()) < gross2:
            R, t, r, Xc_fin = _lm(proj, R0, t0v, X, U, "none", 1.0, p.max_iter, Wt)
            ls_done = float((r * r).sum(axis=1).max()) < c2
            if not ls_done:
                r = None
        if r is None:
            R, t, r, Xc_fin = _lm(
                proj, R0, t0v, X, U, p.robust_loss, p.robust_scale_px, min(4, p.max_iter), Wt
            )

        # 3. reject inconsistent tags, re-solve the inliers with plain least squares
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
                for i in np.nonzero(bad)[0]:
                    reasons[i] = self._reason(s[i], p.reject_px)
                inl[:] = False
                break
            # gross offenders all at once, marginal ones one at a time (worst first):
            # one bad tag can drag good ones a little off before it is removed
            gross = bad & (worst > 3.0 * p.reject_px)
            drop = np.nonzero(gross)[0] if gross.any() else [int(np.argmax(np.where(bad, worst, -1.0)))]
            for i in drop:
                reasons[int(i)] = self._reason(s[i], p.reject_px)
                inl[i] = False
            sel = np.repeat(inl, 4)
            R, t, _ = solve_pose(
                proj,
                R,
                t,
                X[sel],
                U[sel],
                loss=p.robust_loss,
                scale=p.robust_scale_px,
                max_iter=p.max_iter,
                W=None if Wt is None else Wt[sel],
            )
            r, Xc_all = proj.residuals(R, t, X, U, Wt)
            front = (Xc_all[:, 2] > 1e-6).reshape(n_u, 4).all(axis=1)
        for i, why in reasons.items():
            c = by_id.get(ids_u[i])
            if c is not None:
                c.inlier, c.reason = False, why
        if not inl.any():
            flags.append("no_consistent_tags")
            return finish(out)
        if inl.all():
            Xi, Ui, Wi = X, U, Wt
        else:
            sel = np.repeat(inl, 4)
            Xi, Ui = X[sel], U[sel]
            Wi = None if Wt is None else Wt[sel]
        if ls_done and inl.all():
            r_in = r  # the fast path's least squares is already the final solution
        else:
            R, t, r_in = solve_pose(proj, R, t, Xi, Ui, loss="none", max_iter=p.max_iter, W=Wi)
        n_in = int(inl.sum())

        # 5. ambiguity with few tags: refine the best alternative hypothesis
        quality_cap = 100
        if n_in <= 2:
            rms = float(np.sqrt(np.mean((r_in * r_in).sum(axis=1))))
            alt = None
            order = np.argsort(score)
            for h in order:
                Rh = hyp[h, :3, :3]
                if np.arccos(np.clip((np.trace(Rh.T @ R) - 1) / 2, -1, 1)) > np.radians(5):
                    alt = h
                    break
            # a lone tag whose own IPPE solutions fit about equally well is ambiguous even
            # when both refine to nearby minima (the rotation is then poorly determined)
            lone = int(np.nonzero(inl)[0][0]) if n_in == 1 else None
            ambiguous = lone is not None and float(obs.ambiguity[usable[lone]]) > p.ambiguity_ratio_max
            if ambiguous and prev is not None:
                quality_cap = 30
                flags.append("ambiguity_resolved_by_prior")
                # both solutions of the lone tag, the one nearer the previous rotation wins
                sols = obs.T_CA[usable[lone]] @ T_AW[lone]
                d = [np.arccos(np.clip((np.trace(prev[1].T @ T[:3, :3]) - 1) / 2, -1, 1)) for T in sols]
                k = int(np.argmin(d))
                R, t, r_in = solve_pose(
                    proj, sols[k, :3, :3], sols[k, :3, 3], Xi, Ui, loss="none", max_iter=p.max_iter, W=Wi
                )
                alt = None
            if alt is not None and not ambiguous:
                Ra, ta, ra = solve_pose(
                    proj, hyp[alt, :3, :3], hyp[alt, :3, 3], Xi, Ui, loss="none", max_iter=p.max_iter, W=Wi
                )
                rms_a = float(np.sqrt(np.mean((ra * ra).sum(axis=1))))
                ang = np.arccos(np.clip((np.trace(Ra.T @ R) - 1) / 2, -1, 1))
                if ang > np.radians(5) and rms / max(rms_a, 1e-12) > p.ambiguity_ratio_max:
                    ambiguous = True
                    if prev is not None:
                        d_best = np.arccos(np.clip((np.trace(prev[1].T @ R) - 1) / 2, -1, 1))
                        d_alt = np.arccos(np.clip((np.trace(prev[1].T @ Ra) - 1) / 2, -1, 1))
                        if d_alt < d_best:
                            R, t, r_in = Ra, ta, ra
                        quality_cap = 30
                        flags.append("ambiguity_resolved_by_prior")
            if ambiguous and prev is None:
                for i in np.nonzero(inl)[0].tolist():
                    c = by_id.get(ids_u[i])
                    if c is not None:
                        c.reason = "multitag: ambiguous (two poses fit), no previous pose"
                flags.append("ambiguous_no_prior")
                out.n_used = 0
                return finish(out)

        # 4. covariance of (dt, dθ) -> (p_WB, φ_W)
        H = normal_matrix(proj, np.dot(Xi, R.T) + t, Wi)
        ok, H_inv = cv2.invert(H, flags=cv2.DECOMP_LU)
        cov_d = H_inv * p.sigma_px**2 if ok else np.eye(6)
        RT = R.T
        A = np.zeros((6, 6))
        A[:3, :3] = -RT
        A[:3, 3:] = np.dot(RT, self._skew_pCB)
        A[3:, 3:] = -RT
        cov = A @ cov_d @ A.T
        if n_in == 1:
            # a lone tag pins its rotation poorly and the linearisation is optimistic there
            # (errors of several linear sigmas seen in tests): report 3x the sigma
            cov *= 9.0
        T_WC = np.eye(4)
        T_WC[:3, :3], T_WC[:3, 3] = RT, -RT @ t
        T_WB = T_WC @ self.T_CB
        pos = T_WB[:3, 3].copy()
        q = rot_to_quat1(T_WB[:3, :3])

        # 6. re-initialisation / jump gate, temporal stage
        verdict = self.gate.check(stamp, pos, q)
        if verdict == "held":
            for c in cands:
                c.inlier, c.reason = False, "multitag: jump held until the next frames confirm it"
            flags.append("jump_held")
            return finish(out)
        if verdict == "reset":
            self.fir.reset()
            self.cv.reset()
            flags.append("reset")
        self.prev = (stamp, R.copy(), t.copy())
        if p.temporal == "fir":
            pos, q = self.fir.push(stamp, pos, q)
        elif p.temporal == "cv":
            pos, cpos = self.cv.update(stamp, pos, cov[:3, :3])
            cov[:3, :3] = cpos
            cov[:3, 3:] = 0.0
            cov[3:, :3] = 0.0

        rf = r_in.reshape(-1)
        rms = math.sqrt(float(np.dot(rf, rf)) / len(r_in))
        n_corners = 4 * n_in
        qual = 100.0 * min(1.0, n_corners / 12.0) * min(1.0, 2.0 * p.sigma_px / max(rms, 2.0 * p.sigma_px))
        if reasons:  # (otherwise no candidate was touched; with duplicate ids one may have been)
            for i in np.nonzero(inl)[0].tolist():
                c = by_id.get(ids_u[i])
                if c is not None:
                    c.inlier, c.reason = True, ""
        out.valid = True
        out.p, out.q, out.cov = pos, q, cov
        out.n_used = n_in
        if n_in == 1:
            quality_cap = min(quality_cap, 30)
        out.quality = max(1, min(100, round(min(qual, quality_cap))))
        return finish(out)

    @staticmethod
    def _reason(s: F64, thr: float) -> str:
        off = s > thr
        if off.sum() == 1:
            k = int(np.argmax(s))
            return f"multitag: corner {k} off by {s[k]:.1f} px (> {thr:g}): occluded or displaced corner"
        return f"multitag: corners {s.mean():.1f} px from the joint pose (> {thr:g}): misdecoded id or wrong map entry"


ESTIMATOR = MultiTagEstimator
