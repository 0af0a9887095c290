"""Refine a tag map from a recorded flight: tag poses and camera poses jointly (bundle adjustment).

Unknowns: T_CW per frame (camera), T_WA per tag and, when the map records printed sheets,
T_WS per sheet. Cost (all terms whitened, one robust loss over all of them):

1. corner reprojection: r = W (proj(T_CW T_WA x_k) - u_k) / sigma_px per corner k, in the
   undistorted K (multitag's Projector) whitened by W = d(raw px)/d(undistorted px) so that
   the noise is measured in raw pixels (multitag's raw-pixel metric, a fisheye needs it);
2. prior: a free tag's (dt, phi) from its nominal pose over (sigma_position, sigma_rotation);
   a sheet's (dt, phi) from its nominal pose over the same sigmas (the sheet is what a person
   lays by hand);
3. sheet tie: a tag on a sheet stays where the print puts it on its sheet,
   (t_A - (R_S o_A + t_S)) / sigma_tie_position and (phi_A - phi_S) / sigma_tie_rotation.
   A small per-tag term rather than a pure rigid sheet: a printer scales (0.5 % is 0.7 mm
   at 15 cm from a sheet's centre), which a rigid sheet cannot absorb; the tie sigma is
   the print's accuracy and still carries a tag seen in few frames with its sheet.

The prior fixes the gauge (the map frame is where the nominal map says the tags, or
sheets, are; a per-tag sigma in the map's ``prior`` block can pin an anchor). Rotations are
parametrised as R = exp(phi) R_0 about the nominal (tags, sheets) or initial (cameras)
orientation, with the exact SO(3) left Jacobian, positions additively.

Moved tags: after a first solve, a tag whose refined pose lies more than ``moved_sigmas``
prior sigmas from its nominal pose is named moved, its prior (or sheet tie) is released
and the problem solved again, so that a re-stuck tag neither pulls the gauge nor its sheet.
A tag whose corner residuals stay large is named inconsistent (it moved during the flight,
or a misdecoded id).

Solver: scipy.optimize.least_squares (trf, LSMR, analytic sparse Jacobian built from
multitag's Projector). Posterior covariance per tag: the tag blocks of (J^T J)^-1 after
eliminating the cameras (Schur complement), times the unit-weight variance of the fit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import least_squares

from services.estimator.factory import make_estimator
from services.estimator.methods.multitag import MultiTagEstimator, Projector
from tagvio.camera_model import CameraModel
from tagvio.errors import TagvioError
from tagvio.geometry import invert, quat_to_rot, transform
from tagvio.mapsheets import Sheet
from tagvio.tagmap import Tag, TagMap, build_map, tag_corners_local

F64 = NDArray[np.float64]
Frames = Sequence[tuple[int, Sequence[tuple[int, F64]]]]
"""[(stamp_ns, [(tag_id, raw corners (4, 2) px, C library order), ...]), ...]"""
Progress = Callable[[str], None]


class RefineError(TagvioError):
    """Nothing to refine (no frame with a pose, no tag of the map observed)."""


@dataclass(frozen=True)
class Sigma:
    """A pose sigma: position (m) and rotation (rad), per axis."""

    position_m: float
    rotation_rad: float


@dataclass(frozen=True)
class MapPrior:
    """How well the nominal map is laid: default and per-tag sigmas, printed sheets."""

    default: Sigma = Sigma(0.005, math.radians(1.0))
    tags: dict[int, Sigma] = field(default_factory=dict)
    sheets: tuple[Sheet, ...] = ()
    tie: Sigma = Sigma(0.0005, math.radians(0.1))

    def of(self, tag_id: int) -> Sigma:
        """The prior sigma of one tag."""
        return self.tags.get(tag_id, self.default)


@dataclass(frozen=True)
class RefineOptions:
    """Solver settings.

    sigma_px: corner noise (px) the reprojection residuals are divided by.
    loss / loss_scale: robust loss of scipy's least_squares over every whitened residual
        (scale in sigmas: 1.5 keeps inlier corners quadratic and bounds a bad one).
    moved_sigmas: a tag this many prior sigmas from its nominal pose is named moved.
    inconsistent_px: a tag whose RMS corner residual stays above this is named inconsistent.
    """

    sigma_px: float = 0.5
    loss: Literal["huber", "cauchy", "linear"] = "huber"
    loss_scale: float = 1.5
    moved_sigmas: float = 4.0
    inconsistent_px: float = 2.0
    max_nfev: int = 50
    rounds: int = 3


@dataclass
class Problem:
    """Observations as flat arrays: one row per (frame, tag) observation."""

    stamps: list[int]
    tag_ids: list[int]
    frame_of: NDArray[np.int64]  # (K,)
    tag_of: NDArray[np.int64]  # (K,)
    U: F64  # (K, 4, 2) undistorted corners
    W: F64 | None  # (K, 4, 2, 2) raw-pixel metric
    local: F64  # (K, 4, 3) corners in the tag frame
    T_CW0: F64  # (F, 4, 4) initial cameras
    dropped_frames: int = 0
    unknown_ids: int = 0


@dataclass
class TagResult:
    """What refinement did to one tag."""

    id: int
    frames: int
    shift_m: F64
    rotation_deg: float
    sigma_position_m: F64
    sigma_rotation_deg: F64
    cov: F64
    rms_px: float
    sheet: str | None
    moved: bool = False
    inconsistent: bool = False


@dataclass
class SheetResult:
    """What refinement did to one sheet: rigid shift/rotation, and a scale fitted to its tags."""

    name: str
    tags: int
    observations: int
    shift_m: F64
    rotation_deg: float
    scale: float
    sigma_position_m: F64


@dataclass
class RefineResult:
    """The refined map and its report."""

    tag_map: TagMap
    tags: dict[int, TagResult]
    sheets: dict[str, SheetResult]
    T_WC: dict[int, F64]
    rms_px: float
    frames: int
    observations: int
    residuals: int
    parameters: int
    seconds: float
    dropped_frames: int
    rounds: int

    @property
    def moved(self) -> list[int]:
        """Ids named moved (prior released)."""
        return sorted(t.id for t in self.tags.values() if t.moved)

    @property
    def inconsistent(self) -> list[int]:
        """Ids whose residuals stayed large."""
        return sorted(t.id for t in self.tags.values() if t.inconsistent)


def _rotvec(R: F64) -> F64:
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_matrix(R).as_rotvec())


def initial_cameras(
    tag_map: TagMap, camera: CameraModel, detections: Sequence[dict[str, Any]]
) -> tuple[dict[int, F64], MultiTagEstimator]:
    """T_CW per frame stamp from the multitag solve on the nominal map (frames without one skipped)."""
    est = make_estimator("multitag", tag_map, None, camera)
    assert isinstance(est, MultiTagEstimator)
    out: dict[int, F64] = {}
    for det in detections:
        res = est.update(det, None)
        if res["valid"]:
            T_WC = transform(quat_to_rot(res["q"]), res["p"])
            out[int(det["stamp_ns"])] = invert(T_WC)
    return out, est


def build_problem(
    tag_map: TagMap, camera: CameraModel, frames: Frames, T_CW: dict[int, F64], est: MultiTagEstimator
) -> Problem:
    """Flatten the frames that have an initial camera pose into observation arrays."""
    stamps = [s for s, _ in frames if s in T_CW]
    fidx = {s: i for i, s in enumerate(stamps)}
    ids = sorted({int(t) for s, tags in frames if s in fidx for t, _ in tags if int(t) in tag_map})
    tidx = {t: i for i, t in enumerate(ids)}
    f_of, t_of, raw, local = [], [], [], []
    unknown = 0
    for s, tags in frames:
        if s not in fidx:
            continue
        for tid, c in tags:
            if int(tid) not in tidx:
                unknown += 1
                continue
            f_of.append(fidx[s])
            t_of.append(tidx[int(tid)])
            raw.append(np.asarray(c, dtype=np.float64).reshape(4, 2))
            local.append(tag_corners_local(tag_map.tags[int(tid)].size))
    if not f_of:
        raise RefineError("no frame with an initial pose observes a tag of the map")
    R = np.array(raw)
    U = camera.undistort_pixels(R.reshape(-1, 2))
    W = est._raw_metric(U)  # the estimator's own raw-pixel metric (None without distortion)
    return Problem(
        stamps=stamps,
        tag_ids=ids,
        frame_of=np.array(f_of),
        tag_of=np.array(t_of),
        U=U.reshape(-1, 4, 2),
        W=None if W is None else W.reshape(-1, 4, 2, 2),
        local=np.array(local),
        T_CW0=np.array([T_CW[s] for s in stamps]),
        dropped_frames=len(frames) - len(stamps),
        unknown_ids=unknown,
    )


class _Model:
    """The least-squares problem: parameter layout, residuals and their sparse Jacobian.

    x = [cameras (F, 6): (t, theta), tags (N, 6): (dt, phi), sheets (S, 6): (dt, phi)];
    camera R_CW = exp(theta) R_0, t_CW = t_0 + t; tag R_WA = exp(phi) R_0, t_WA = t_0 + dt
    (nominal R_0, t_0), sheets likewise. Residual blocks: reprojection (8 per observation),
    tag priors (6 per tag), sheet ties (6 per tag), sheet priors (6 per sheet); a released
    or inapplicable row has weight 0.
    """

    def __init__(self, pb: Problem, tag_map: TagMap, camera: CameraModel, prior: MapPrior, sigma_px: float):
        self.pb = pb
        self.proj = Projector(camera.K)
        self.sigma_px = sigma_px
        self.F, self.N = len(pb.stamps), len(pb.tag_ids)
        tags = [tag_map.tags[t] for t in pb.tag_ids]
        self.R0 = np.array([t.T_WA[:3, :3] for t in tags])
        self.t0 = np.array([t.T_WA[:3, 3] for t in tags])
        index = {t: i for i, t in enumerate(pb.tag_ids)}
        self.sheets = [s for s in prior.sheets if any(t in index for t in s.tags)]
        self.S = len(self.sheets)
        self.sheet_of = np.full(self.N, -1)
        for k, s in enumerate(self.sheets):
            for t in s.tags:
                if t in index:
                    self.sheet_of[index[t]] = k
        self.RS0 = np.array([self.R0[self.sheet_of == k][0] for k in range(self.S)]).reshape(-1, 3, 3)
        self.tS0 = np.array([self.t0[self.sheet_of == k].mean(axis=0) for k in range(self.S)]).reshape(-1, 3)
        on = self.sheet_of >= 0
        self.offset = np.zeros((self.N, 3))  # o_A: nominal tag centre in its sheet's frame
        if on.any():
            k = self.sheet_of[on]
            self.offset[on] = np.einsum("nji,nj->ni", self.RS0[k], self.t0[on] - self.tS0[k])
        sig = [prior.of(t) for t in pb.tag_ids]
        self.inv_prior = np.array([[1 / s.position_m] * 3 + [1 / s.rotation_rad] * 3 for s in sig])
        d = prior.default
        self.inv_sheet = np.array([1 / d.position_m] * 3 + [1 / d.rotation_rad] * 3)
        self.inv_tie = np.array([1 / prior.tie.position_m] * 3 + [1 / prior.tie.rotation_rad] * 3)
        self.released = np.zeros(self.N, dtype=bool)
        self.n = 6 * (self.F + self.N + self.S)
        self.m_reproj = 8 * len(pb.frame_of)

    # -- state ------------------------------------------------------------------------

    def split(self, x: F64) -> tuple[F64, F64, F64]:
        """(cameras (F, 6), tags (N, 6), sheets (S, 6)) views of x."""
        c = x[: 6 * self.F].reshape(-1, 6)
        t = x[6 * self.F : 6 * (self.F + self.N)].reshape(-1, 6)
        return c, t, x[6 * (self.F + self.N) :].reshape(-1, 6)

    def poses(self, x: F64) -> tuple[F64, F64, F64, F64, F64, F64]:
        """R_CW, t_CW (cameras), R_WA, t_WA (tags), R_WS, t_WS (sheets) at x."""
        c, t, s = self.split(x)
        T0 = self.pb.T_CW0
        R_CW = np.einsum("fij,fjk->fik", _exp_many(c[:, 3:]), T0[:, :3, :3])
        R_WA = np.einsum("nij,njk->nik", _exp_many(t[:, 3:]), self.R0)
        R_WS = np.einsum("nij,njk->nik", _exp_many(s[:, 3:]), self.RS0)
        return R_CW, T0[:, :3, 3] + c[:, :3], R_WA, self.t0 + t[:, :3], R_WS, self.tS0 + s[:, :3]

    def weights(self) -> tuple[F64, F64]:
        """Per-tag weights of the prior rows and of the tie rows (0 or 1)."""
        free = (self.sheet_of < 0) & ~self.released
        tied = (self.sheet_of >= 0) & ~self.released
        return free.astype(float), tied.astype(float)

    # -- residuals --------------------------------------------------------------------

    def _reproj(self, x: F64) -> tuple[F64, F64, F64, F64, F64]:
        """(whitened residuals (M, 2), X_C (M, 3), rotated corner offsets V (M, 3), R_CW, t_CW)."""
        pb = self.pb
        R_CW, t_CW, R_WA, t_WA, _, _ = self.poses(x)
        V = np.einsum("kij,kcj->kci", R_WA[pb.tag_of], pb.local)
        Xw = V + t_WA[pb.tag_of][:, None, :]
        Xc = np.einsum("kij,kcj->kci", R_CW[pb.frame_of], Xw) + t_CW[pb.frame_of][:, None, :]
        W = None if pb.W is None else pb.W.reshape(-1, 2, 2)
        r, _ = self.proj.residuals(np.eye(3), np.zeros(3), Xc.reshape(-1, 3), pb.U.reshape(-1, 2), W)
        return r / self.sigma_px, Xc.reshape(-1, 3), V.reshape(-1, 3), R_CW, t_CW

    def _ties(self, x: F64) -> F64:
        """Sheet-tie residuals (N, 6) (unweighted, whitened)."""
        _, t, s = self.split(x)
        if not self.S:
            return np.zeros((self.N, 6))
        _, _, _, t_WA, R_WS, t_WS = self.poses(x)
        k = np.maximum(self.sheet_of, 0)
        pos = t_WA - (np.einsum("nij,nj->ni", R_WS[k], self.offset) + t_WS[k])
        rot = t[:, 3:] - s[k, 3:]
        return np.concatenate([pos, rot], axis=1) * self.inv_tie

    def residuals(self, x: F64) -> F64:
        """All residuals (reprojection, tag priors, ties, sheet priors), whitened."""
        r = self._reproj(x)[0]
        _, t, s = self.split(x)
        w_free, w_tie = self.weights()
        return np.concatenate(
            [
                r.reshape(-1),
                (t * self.inv_prior * w_free[:, None]).reshape(-1),
                (self._ties(x) * w_tie[:, None]).reshape(-1),
                (s * self.inv_sheet).reshape(-1),
            ]
        )

    def reproj_rms_px(self, x: F64) -> F64:
        """RMS corner residual (px, raw-pixel metric) per observation (K,)."""
        r = self._reproj(x)[0].reshape(-1, 8) * self.sigma_px
        return np.sqrt((r * r).mean(axis=1) * 2.0)

    # -- Jacobian ---------------------------------------------------------------------

    def _reproj_jac(self, x: F64) -> sp.csr_matrix:
        """d reprojection / d (camera, tag): 12 non-zeros per row, CSR built directly."""
        pb = self.pb
        c, t, _ = self.split(x)
        _, Xc, V, R_CW, t_CW = self._reproj(x)
        W = None if pb.W is None else pb.W.reshape(-1, 2, 2)
        A = self.proj.jacobian(Xc, W)[:, :, :3] / self.sigma_px  # d r / d X_C (M, 2, 3)
        f = np.repeat(pb.frame_of, 4)
        k = np.repeat(pb.tag_of, 4)
        Jl_c = _left_jac_many(c[:, 3:])[f]
        Jl_t = _left_jac_many(t[:, 3:])[k]
        a = Xc - t_CW[f]  # R_CW X_W
        # g (-[a]x) = a x g for a row g: d/d theta = (a x g) J_l(theta)
        d_theta = np.einsum("mri,mij->mrj", np.cross(a[:, None, :], A), Jl_c)
        AR = np.einsum("mri,mij->mrj", A, R_CW[f])  # d / d t_WA
        d_phi = np.einsum("mri,mij->mrj", np.cross(V[:, None, :], AR), Jl_t)
        data = np.concatenate([A, d_theta, AR, d_phi], axis=2).reshape(-1)
        cam_cols = 6 * f[:, None] + np.arange(6)
        tag_cols = 6 * (self.F + k[:, None]) + np.arange(6)
        cols = np.repeat(np.concatenate([cam_cols, tag_cols], axis=1), 2, axis=0).reshape(-1)
        rows = len(Xc) * 2
        indptr = np.arange(rows + 1) * 12
        return sp.csr_matrix((data, cols, indptr), shape=(rows, self.n))

    def _map_jac(self, x: F64) -> sp.csr_matrix:
        """d (tag priors, ties, sheet priors) / d x."""
        N, S, F = self.N, self.S, self.F
        _, t, s = self.split(x)
        w_free, w_tie = self.weights()
        tag0 = 6 * F
        sh0 = 6 * (F + N)
        rows: list[F64] = []
        cols: list[F64] = []
        vals: list[F64] = []
        # tag priors: diag(inv_prior) on the tag block
        i6 = np.arange(6 * N)
        rows.append(i6)
        cols.append(tag0 + i6)
        vals.append((self.inv_prior * w_free[:, None]).reshape(-1))
        base = 6 * N
        if S:
            k = np.maximum(self.sheet_of, 0)
            wt = (w_tie[:, None] * self.inv_tie).reshape(-1)
            rows += [base + i6, base + i6]
            cols += [tag0 + i6, (sh0 + 6 * k[:, None] + np.arange(6)).reshape(-1)]
            vals += [wt, -wt]
            # position tie vs sheet rotation: +[exp(phi_S) R_S0 o]x J_l(phi_S)
            R_WS = _exp_many(s[:, 3:]) @ self.RS0
            v = np.einsum("nij,nj->ni", R_WS[k], self.offset)
            B = np.einsum("nij,njk->nik", _skew_many(v), _left_jac_many(s[:, 3:])[k])
            B *= (w_tie * self.inv_tie[0])[:, None, None]
            r_idx = base + 6 * np.arange(N)[:, None, None] + np.arange(3)[None, :, None]
            c_idx = sh0 + 6 * k[:, None, None] + 3 + np.arange(3)[None, None, :]
            rows.append(np.broadcast_to(r_idx, B.shape).reshape(-1))
            cols.append(np.broadcast_to(c_idx, B.shape).reshape(-1))
            vals.append(B.reshape(-1))
        base += 6 * N
        i6s = np.arange(6 * S)
        rows.append(base + i6s)
        cols.append(sh0 + i6s)
        vals.append(np.tile(self.inv_sheet, S))
        m = 12 * N + 6 * S
        J = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, self.n))
        return J.tocsr()

    def jacobian(self, x: F64) -> sp.csr_matrix:
        """The full sparse Jacobian of :meth:`residuals`."""
        return sp.vstack([self._reproj_jac(x), self._map_jac(x)], format="csr")


def _exp_many(w: F64) -> F64:
    """exp_so3 of each row of w (n, 3) -> (n, 3, 3)."""
    from scipy.spatial.transform import Rotation

    if not len(w):
        return np.zeros((0, 3, 3))
    return np.asarray(Rotation.from_rotvec(w).as_matrix()).reshape(-1, 3, 3)


def _skew_many(v: F64) -> F64:
    """[v]x of each row (n, 3) -> (n, 3, 3)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def _left_jac_many(phi: F64) -> F64:
    """left_jacobian of each row (n, 3) -> (n, 3, 3)."""
    th = np.sqrt((phi * phi).sum(axis=1))
    K = _skew_many(phi)
    small = th < 1e-8
    ts = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(ts)) / ts**2)
    b = np.where(small, 1.0 / 6.0, (ts - np.sin(ts)) / ts**3)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _solve(model: _Model, x0: F64, opts: RefineOptions, say: Progress) -> tuple[F64, Any]:
    """One least_squares run from x0."""
    t0 = time.perf_counter()
    res = least_squares(
        model.residuals,
        x0,
        jac=model.jacobian,
        method="trf",
        tr_solver="lsmr",
        x_scale="jac",
        loss=opts.loss,
        f_scale=opts.loss_scale,
        max_nfev=opts.max_nfev,
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
    )
    rms = float(np.sqrt(np.mean(model.reproj_rms_px(res.x) ** 2)))
    say(f"  {res.nfev} evaluations, {time.perf_counter() - t0:.1f} s, corner RMS {rms:.3f} px ({res.message})")
    return res.x, res


def _excess(model: _Model, x: F64) -> F64:
    """Per tag: how many sigmas its refined pose lies from its prior (free) or sheet (tied)."""
    _, t, _ = model.split(x)
    prior = np.maximum(
        np.linalg.norm(t[:, :3] * model.inv_prior[:, :3], axis=1),
        np.linalg.norm(t[:, 3:] * model.inv_prior[:, 3:], axis=1),
    )
    tie = model._ties(x)
    tied = np.maximum(np.linalg.norm(tie[:, :3], axis=1), np.linalg.norm(tie[:, 3:], axis=1))
    return np.where(model.sheet_of >= 0, tied, prior)


def refine(
    tag_map: TagMap,
    camera: CameraModel,
    frames: Frames,
    detections: Sequence[dict[str, Any]],
    prior: MapPrior | None = None,
    opts: RefineOptions | None = None,
    progress: Progress | None = None,
) -> RefineResult:
    """Refine ``tag_map`` from recorded corners (see the module docstring).

    Args:
        tag_map: the nominal map (the prior, and the initial value).
        camera: the camera the corners come from.
        frames: raw corners per frame.
        detections: the same frames as Detections messages (the multitag initialisation).
        prior: sigmas and sheets (default: 5 mm / 1 deg per tag, no sheets).
        opts: solver settings.
        progress: called with a line of text at each stage.

    Raises:
        RefineError: no frame could be initialised, or none sees a map tag.
    """
    prior = prior or MapPrior()
    opts = opts or RefineOptions()
    say = progress or (lambda _s: None)
    wall = time.perf_counter()
    say(f"initialising {len(detections)} frames with multitag on the nominal map")
    T_CW, est = initial_cameras(tag_map, camera, detections)
    if not T_CW:
        raise RefineError("multitag found no pose in any frame: wrong camera, map or recording?")
    pb = build_problem(tag_map, camera, frames, T_CW, est)
    model = _Model(pb, tag_map, camera, prior, opts.sigma_px)
    say(
        f"{model.F} frames ({pb.dropped_frames} without an initial pose), {len(pb.frame_of)} tag observations, "
        f"{model.N} tags, {model.S} sheets: {model.m_reproj + 12 * model.N + 6 * model.S} residuals, "
        f"{model.n} unknowns"
    )
    x = np.zeros(model.n)
    res = None
    rounds = 0
    for rounds in range(1, opts.rounds + 1):
        say(f"round {rounds}: {int(model.released.sum())} tag(s) released")
        x, res = _solve(model, x, opts, say)
        new = (_excess(model, x) > opts.moved_sigmas) & ~model.released
        if not new.any() or rounds == opts.rounds:
            break
        say("  moved: " + ", ".join(str(pb.tag_ids[i]) for i in np.nonzero(new)[0]))
        model.released |= new
    assert res is not None
    return _result(model, x, res, tag_map, opts, rounds, time.perf_counter() - wall)


def map_covariance(model: _Model, J: sp.spmatrix, s0: float) -> F64:
    """Posterior covariance blocks (N + S, 6, 6) of the tags and sheets (cameras eliminated).

    H = J^T J; Schur complement on the block-diagonal camera part; the reduced system is
    inverted densely (6 (N + S) unknowns) and scaled by the unit-weight variance s0^2.
    """
    H = (J.T @ J).tocsr()
    nc = 6 * model.F
    Hcc = sp.bsr_matrix(H[:nc, :nc], blocksize=(6, 6))  # block diagonal: cameras share no term
    blocks = np.zeros((model.F, 6, 6))
    rows = np.repeat(np.arange(model.F), np.diff(Hcc.indptr))
    diag = Hcc.indices == rows
    blocks[rows[diag]] = Hcc.data[diag]
    inv = np.linalg.inv(blocks + 1e-12 * np.eye(6))
    Hcc_inv = sp.block_diag(list(inv), format="csr")
    Hmc = H[nc:, :nc]
    Smat = (H[nc:, nc:] - Hmc @ Hcc_inv @ Hmc.T).toarray()
    C = np.linalg.inv(Smat) * s0 * s0
    k = np.arange(len(C) // 6)
    return C.reshape(len(k), 6, len(k), 6)[k, :, k, :]


def _angle_deg(R: F64) -> float:
    return math.degrees(float(np.linalg.norm(_rotvec(R))))


def _similarity_scale(a: F64, b: F64) -> float:
    """Scale of the best similarity mapping points a (n, 3) onto b (Umeyama); nan below 3 points."""
    if len(a) < 3:
        return float("nan")
    ac, bc = a - a.mean(axis=0), b - b.mean(axis=0)
    var = float((ac * ac).sum())
    if var <= 0:
        return float("nan")
    U, D, Vt = np.linalg.svd(bc.T @ ac)
    d = np.sign(np.linalg.det(U @ Vt))
    return float((D[0] + D[1] + d * D[2]) / var)


def _result(
    model: _Model, x: F64, res: Any, tag_map: TagMap, opts: RefineOptions, rounds: int, seconds: float
) -> RefineResult:
    pb = model.pb
    R_CW, t_CW, R_WA, t_WA, R_WS, t_WS = model.poses(x)
    rms_obs = model.reproj_rms_px(x)
    dof = max(1, model.m_reproj - model.n)
    r = model._reproj(x)[0]
    s0 = float(np.sqrt((r * r).sum() / dof))
    cov = map_covariance(model, res.jac, s0)
    frames_per_tag = np.bincount(pb.tag_of, minlength=model.N)
    tags: dict[int, TagResult] = {}
    new_tags: dict[int, Tag] = {t.id: t for t in tag_map}
    for i, tid in enumerate(pb.tag_ids):
        T = transform(R_WA[i], t_WA[i])
        new_tags[tid] = Tag(id=tid, size=tag_map.tags[tid].size, T_WA=T)
        obs = rms_obs[pb.tag_of == i]
        k = int(model.sheet_of[i])
        tags[tid] = TagResult(
            id=tid,
            frames=int(frames_per_tag[i]),
            shift_m=t_WA[i] - model.t0[i],
            rotation_deg=_angle_deg(R_WA[i] @ model.R0[i].T),
            sigma_position_m=np.sqrt(np.diag(cov[i])[:3]),
            sigma_rotation_deg=np.degrees(np.sqrt(np.diag(cov[i])[3:])),
            cov=cov[i],
            rms_px=float(np.sqrt(np.mean(obs**2))) if len(obs) else float("nan"),
            sheet=model.sheets[k].name if k >= 0 else None,
            moved=bool(model.released[i]),
            inconsistent=bool(len(obs) and np.median(obs) > opts.inconsistent_px),
        )
    sheets = _sheet_results(model, R_WS, t_WS, t_WA, frames_per_tag, cov, new_tags, tag_map)
    refined = build_map(new_tags.values(), family=tag_map.family, frame=tag_map.frame, source="refined")
    return RefineResult(
        tag_map=refined,
        tags=tags,
        sheets=sheets,
        T_WC={s: invert(transform(R_CW[f], t_CW[f])) for f, s in enumerate(pb.stamps)},
        rms_px=float(np.sqrt(np.mean(rms_obs**2))),
        frames=model.F,
        observations=len(pb.frame_of),
        residuals=int(len(res.fun)),
        parameters=model.n,
        seconds=seconds,
        dropped_frames=pb.dropped_frames,
        rounds=rounds,
    )


def _sheet_results(
    model: _Model,
    R_WS: F64,
    t_WS: F64,
    t_WA: F64,
    frames_per_tag: NDArray[np.int64],
    cov: F64,
    new_tags: dict[int, Tag],
    tag_map: TagMap,
) -> dict[str, SheetResult]:
    """Per sheet: its rigid correction, a fitted print scale; unobserved tags follow their sheet."""
    out: dict[str, SheetResult] = {}
    index = {t: i for i, t in enumerate(model.pb.tag_ids)}
    for k, sh in enumerate(model.sheets):
        D = R_WS[k] @ model.RS0[k].T  # nominal -> refined, about the sheet's nominal centre
        for tid in sh.tags:
            if tid in tag_map.tags and tid not in index:
                T0 = tag_map.tags[tid].T_WA
                p = D @ (T0[:3, 3] - model.tS0[k]) + t_WS[k]
                new_tags[tid] = Tag(id=tid, size=tag_map.tags[tid].size, T_WA=transform(D @ T0[:3, :3], p))
        members = model.sheet_of == k
        out[sh.name] = SheetResult(
            name=sh.name,
            tags=int(members.sum()),
            observations=int(frames_per_tag[members].sum()),
            shift_m=t_WS[k] - model.tS0[k],
            rotation_deg=_angle_deg(D),
            scale=_similarity_scale(model.t0[members], t_WA[members]),
            sigma_position_m=np.sqrt(np.diag(cov[model.N + k])[:3]),
        )
    return out
