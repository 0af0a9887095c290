"""Refine a tag map from a recorded flight: tag poses and camera poses jointly (bundle adjustment).

Unknowns (GTSAM Pose3): T_WC per frame, T_WA per tag and, when the map records printed
sheets, T_WS per sheet and its print scale 1 + kappa; one number b, the detector's outward
corner bias (``RefineOptions.corner_bias``). Factors:

1. corner reprojection, one factor per (frame, tag): the 4 corners' residuals
   (W (proj(T_CW T_WA (1 + kappa) x_k) - u_k) + b d_k) / sigma_px in the undistorted K
   (d_k: the unit direction of corner k away from its tag's centre; kappa: the print scale
   of the tag's sheet, or for a tag cut by a page edge of the page its centre is on), whitened by
   W = d(raw px)/d(undistorted px) so that the noise is measured in raw pixels (multitag's
   raw-pixel metric; a fisheye needs it), under GTSAM's robust noise model (Huber) on the
   tag's residual norm (a misdecoded or displaced tag is bounded, not averaged in);
2. prior: a free tag's nominal pose with (sigma_position, sigma_rotation) per axis and,
   out of its plane, sigma_tilt and sigma_height (the map's ``prior`` block: a floor holds
   paper flat and at its height; an anchor tag may carry tight sigmas); a sheet's nominal
   pose with the same default sigmas (the sheet is what a person lays by hand);
3. sheet tie: tag on a sheet = sheet pose . (1 + kappa) nominal offset, with the print's
   placement accuracy as sigma (default 0.1 mm / 0.1 deg; the print scale is kappa's): a
   tag seen in few frames follows its sheet.

The priors fix the gauge: the map frame stays where the nominal map (or its anchor) puts it.

Rounds: solve; estimate the corner noise sigma_px from the residuals (so that the data
and the priors are weighted as they deserve); name as moved every tag whose refined position
lies more than ``moved_sigmas`` sigmas from its prior (or off its sheet) and release that
prior (a re-stuck tag must pull neither the gauge nor its sheet); solve again until
nothing changes. A tag whose residuals stay large is named inconsistent (moved during the
flight, or a misdecoded id).

Solver: Levenberg-Marquardt on GTSAM's linearisation, sparse elimination (COLAMD,
multifrontal Cholesky) and Pose3 retraction, the loop itself in Python (``_solve`` says why);
posterior covariances by the Schur complement of the cameras (``_marginals``, equal to
gtsam.Marginals). scipy.optimize.least_squares (trf, LSMR, the same analytic sparse Jacobian)
was measured on the same data and discarded: on TagSLAM test_16 it needed 100 evaluations
(23.6 s, still short of tolerance) where GTSAM converged in 5 iterations (3.8 s) to the
same tag poses within 1 um (bench/README.md has the figures).

Large recordings: at most ``max_frames`` frames, evenly spread in time or (``keyframes``)
the frames that bring new views (consecutive frames at 20 Hz see nearly the same view);
``bench/bench_refine.py`` times a 5-minute recording of the seed map both ways.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, B, K, S, X
from numpy.typing import NDArray

from services.estimator.factory import make_estimator
from services.estimator.methods.multitag import MultiTagEstimator, Projector
from tagvio.camera_model import CameraModel
from tagvio.errors import MapError, TagvioError
from tagvio.geometry import invert, quat_to_rot, skew, transform
from tagvio.mapsheets import Sheet, sheets_from_doc
from tagvio.tagmap import DEFAULT_PRIOR_SIGMA_M, Tag, TagMap, build_map, tag_corners_local

F64 = NDArray[np.float64]
Frames = Sequence[tuple[int, Sequence[tuple[int, F64]]]]
"""[(stamp_ns, [(tag_id, raw corners (4, 2) px, C library order), ...]), ...]"""
Progress = Callable[[str], None]


class RefineError(TagvioError):
    """Nothing to refine (no frame with a pose, no tag of the map observed)."""


@dataclass(frozen=True)
class Sigma:
    """A pose sigma per axis: position (m), rotation (rad), tilt (rad) and height (m).

    Tilt: about the tag's own x and y axes (out of its plane); the rotation's when None.
    Height: along the tag's own z axis (out of its plane: above or below a floor); the
    position's when None.
    """

    position_m: float
    rotation_rad: float
    tilt_rad: float | None = None
    height_m: float | None = None

    @property
    def tilt(self) -> float:
        """The tilt sigma (rad)."""
        return self.rotation_rad if self.tilt_rad is None else self.tilt_rad

    @property
    def height(self) -> float:
        """The height sigma (m)."""
        return self.position_m if self.height_m is None else self.height_m


@dataclass(frozen=True)
class MapPrior:
    """How well the nominal map is laid: default, per-tag and per-sheet sigmas, printed sheets.

    A tag or sheet whose pose was measured (an anchor) carries tight sigmas of its own: it
    then fixes the gauge (where the map frame lies), which images cannot.
    """

    default: Sigma = Sigma(DEFAULT_PRIOR_SIGMA_M, math.radians(1.0))
    tags: dict[int, Sigma] = field(default_factory=dict)
    sheets: tuple[Sheet, ...] = ()
    sheet_sigmas: dict[str, Sigma] = field(default_factory=dict)
    """a sheet's own prior (by name), the default's when absent"""
    tie: Sigma = Sigma(0.0001, math.radians(0.1), math.radians(0.02))
    """a tag on its sheet: where the printer puts it on the page (its scale is the sheet's kappa:
    0.1 mm, measured on the laid seed-map flight: second-flight VO 0.83 mm against 0.90 mm at
    the former 0.5 mm, which had to absorb the print scale); paper lies flat on its sheet (tilt)"""
    scale_sigma: float = 0.01
    """prior sigma of a sheet's print scale - 1 (a printer is off by well under 1 %)."""

    def of(self, tag_id: int) -> Sigma:
        """The prior sigma of one tag."""
        return self.tags.get(tag_id, self.default)

    def of_sheet(self, name: str) -> Sigma:
        """The prior sigma of one sheet's pose."""
        return self.sheet_sigmas.get(name, self.default)


@dataclass(frozen=True)
class RefineOptions:
    """Solver settings.

    sigma_px: corner noise (px, per axis) of the first round at most (it starts from the
        initial residuals' estimate when that is lower); later rounds estimate it.
    loss / loss_px: robust loss on a tag observation's residual, with its threshold as the
        RMS corner residual (px) beyond which the observation is down-weighted.
    moved_sigmas: a tag this many sigmas from its prior (or off its sheet) is named moved.
    inconsistent_px: a tag whose median RMS corner residual stays above this is inconsistent.
    max_frames: frames used at most; 0 = all.
    keyframes, views_per_tag, min_motion_px: choose the frames that bring new views (see
        ``keyframes``; False: spread ``max_frames`` evenly in time). A vehicle that stands
        landed or hovers gives hundreds of frames of one view, whose detector errors repeat
        instead of averaging. Measured, at most 600 keyframes against 300 even frames:
        TagSLAM test_17 (458 frames, so all used) largest tag error 0.025 mm against 0.42 mm;
        the five laid misprint flights' second-flight VO 0.95-1.22x the true map's against
        1.02-1.46x with all 1499 frames (rendered before turned tags were drawn by area; since,
        seed 4: 1.26x against 1.40x with all frames); bench_refine (5-min recording) see
        bench/README.md.
    min_interval_s: frames read at most this often (the reader skips the others undecoded;
        0: every frame. A 20 Hz recording read at 10 Hz loses nothing for the map, a
        slow real recording does: TagSLAM test_17 at 0.1 s kept 289 of 458 frames and its
        largest tag error went from 0.37 to 0.68 mm).
    first_round_iterations: LM iterations of the first round at most: its corner sigma is a
        guess, so it only needs to get near the solution for the residuals to measure the
        noise (two iterations do: the cost is then within 0.1 % of its minimum).
    step_tol_m, relative_tol: convergence (see ``_solve``).
    corner_bias: also estimate the detector's corner bias b (px, raw image) with the map:
        every detected corner sits b outward (b < 0: inward) from where the tag's edges are,
        along its tag's diagonal. A bundle adjustment takes its metric scale from the tag
        sizes, so an unmodelled b scales the map (a tag seen at s px looks 1 + 1.4 b / s
        times its size); b is one number for all tag sizes, hence separable from the map's
        scale only when tags of several sizes (or one size from several heights) are seen.
        Off by default, measured: on the seed map's 75 s laid flight AprilTag's bias is of
        mixed sign by tag size (-0.003, +0.008, -0.006 px on 24, 48, 96 px tags) and b comes
        out -0.0016 +- 0.0018 px, changing nothing; on TagSLAM test_16 (one tag size, few
        tags) b absorbs other model errors (+0.47 px) and moves a tag by 8 mm. The synthetic
        test (tests/services/estimator/test_maprefine_bias.py) shows what it is for.
    corner_bias_sigma_px: prior sigma of b (about 0).
    border_margin: observations with a corner closer to the image border than this fraction
        of the tag's width in the image (at least BORDER_MIN_PX) are left out (0: none).
        AprilTag still decodes a tag that the border cuts but fits its quad to the border,
        and its detected corners then lie within about a tenth of its width of the border:
        on the laid flights (26 800 observations against the projected truth) every corner
        1-17 px off lay within 0.12 widths, and 0.2 leaves out 1.2 % of the observations.
        A tag at the edge of the landed vehicle's view is seen hundreds of times so; it
        named the scaled sheet's tags moved (misprint seeds 2 and 5).
    """

    sigma_px: float = 0.5
    loss: Literal["huber", "cauchy"] = "huber"
    loss_px: float = 1.5
    moved_sigmas: float = 5.0
    inconsistent_px: float = 2.0
    max_frames: int = 600
    keyframes: bool = True
    views_per_tag: int = 40
    min_motion_px: float = 20.0
    min_interval_s: float = 0.0
    max_iterations: int = 50
    first_round_iterations: int = 2
    step_tol_m: float = 1e-5
    relative_tol: float = 1e-6
    rounds: int = 4
    corner_bias: bool = False
    corner_bias_sigma_px: float = 0.1
    border_margin: float = 0.2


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
    D: F64  # (K, 4, 2) unit direction of each raw corner away from its tag's centre (raw image)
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
    unknowns: int
    dropped_frames: int
    factors: int = 0
    rounds: int = 0
    sigma_px: float = 0.0
    seconds: float = 0.0
    corner_bias_px: float | None = None
    """the detector's outward corner bias estimated with the map (None: not estimated)"""
    corner_bias_sigma_px: float | None = None
    border_left_out: int = 0
    """tag observations left out for a corner near the image border (``border_margin``)"""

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
    """T_CW per frame stamp from the multitag solve on the nominal map (frames without one skipped).

    The frames are keyframes, not consecutive, so the jump gate is off. The per-tag
    quarantine stays on: a tag re-stuck centimetres from its nominal place is left out once
    its corners have missed three frames in a row, and the cameras start from the others
    (TagSLAM test_1, its tag 3 moved by 5 cm: largest tag error 0.63 mm with it, 0.81 mm
    without). A keyframe the tracked solve gives no pose, because every tag in view is
    quarantined, is solved on its own: the landed camera of a laid flight sees only two
    tags, 10 mm apart on the nominal map, and lost its last 55 keyframes so.
    """
    no_gate = {"jump_gate_m": 0.0, "jump_gate_rad": 0.0}
    tracked = make_estimator("multitag", tag_map, None, camera, no_gate)
    alone = make_estimator(
        "multitag", tag_map, None, camera, {**no_gate, "quarantine_frames": 0, "relearn_frames": 0}
    )
    assert isinstance(tracked, MultiTagEstimator)
    out: dict[int, F64] = {}
    for det in detections:
        res = tracked.update(det, None)
        if not res["valid"]:
            res = alone.update(det, None)
        if res["valid"]:
            T_WC = transform(quat_to_rot(res["q"]), res["p"])
            out[int(det["stamp_ns"])] = invert(T_WC)
    return out, tracked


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
        seen: set[int] = set()
        for tid, c in tags:
            if int(tid) not in tidx or int(tid) in seen:  # an id twice in a frame: the first is kept
                unknown += 1
                continue
            seen.add(int(tid))
            f_of.append(fidx[s])
            t_of.append(tidx[int(tid)])
            raw.append(np.asarray(c, dtype=np.float64).reshape(4, 2))
            local.append(tag_corners_local(tag_map.tags[int(tid)].size))
    if not f_of:
        raise RefineError("no frame with an initial pose observes a tag of the map")
    R = np.array(raw)
    out = R - R.mean(axis=1, keepdims=True)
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
        D=out / np.linalg.norm(out, axis=2, keepdims=True),
        T_CW0=np.array([T_CW[s] for s in stamps]),
        dropped_frames=len(frames) - len(stamps),
        unknown_ids=unknown,
    )


def _skew4(v: F64) -> F64:
    """[v]x of each row of v (n, 3): (n, 3, 3)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def _obs_factor(
    proj: Projector, obs: tuple[F64, F64 | None, F64, F64], noise: Any, keys: list[int], scaled: bool
) -> gtsam.CustomFactor:
    """The raw-pixel corner residuals W (proj(T_CW T_WA (1 + kappa) x_k) - u_k) + b d_k of one tag in one frame.

    ``obs``: (U, W, local, D) of the observation (see Problem). Keys: T_WC, T_WA, then for a
    tag on a printed sheet (``scaled``) the sheet's print scale 1 + kappa, then, when
    estimated, the detector's outward corner bias b (px along the unit directions d_k).
    One factor per observation keeps the linear system block-sparse (a factor per frame
    made GTSAM eliminate a dense 8n x 6(n+1) block per frame: 4.2 s against 0.4 s per
    elimination on 300 frames of the seed map); ``noise`` carries the corner sigma and the
    robust loss on the tag's 8 residuals. GTSAM's right perturbations xi = (w, v):
    T_WC exp(xi) moves X_C by [X_C]x w - v, T_WA exp(xi) by R_CA (v - [x]x w), kappa by R_CA x;
    all chained through d proj / d X_C; b enters linearly (d_k, from the observed corners).
    """
    fx, fy, cx, cy = proj.fx, proj.fy, proj.cx, proj.cy
    U, W, local, D = obs
    sk_local = _skew4(local)
    biased = len(keys) == 3 + scaled

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[F64] | None) -> F64:
        k = this.keys()
        P = values.atPose3(k[0]).matrix()
        T = values.atPose3(k[1]).matrix()
        scale = 1.0 + float(values.atVector(k[2])[0]) if scaled else 1.0
        R_CA = P[:3, :3].T @ T[:3, :3]
        Xc = (scale * local) @ R_CA.T + (T[:3, 3] - P[:3, 3]) @ P[:3, :3]
        iz = 1.0 / Xc[:, 2]
        xn, yn = Xc[:, 0] * iz, Xc[:, 1] * iz
        r = np.stack([fx * xn + cx, fy * yn + cy], axis=1) - U
        if W is not None:
            r = (W @ r[:, :, None])[:, :, 0]
        if biased:
            r = r + float(values.atVector(k[-1])[0]) * D
        if H is not None:
            J = np.zeros((4, 2, 3))
            J[:, 0, 0], J[:, 0, 2] = fx * iz, -fx * xn * iz
            J[:, 1, 1], J[:, 1, 2] = fy * iz, -fy * yn * iz
            if W is not None:
                J = W @ J
            JR = J @ R_CA
            H[0] = np.concatenate([J @ _skew4(Xc), -J], axis=2).reshape(8, 6)
            H[1] = np.concatenate([-scale * (JR @ sk_local), JR], axis=2).reshape(8, 6)
            if scaled:
                H[2] = (JR @ local[:, :, None]).reshape(8, 1)
            if biased:
                H[-1] = D.reshape(8, 1)
        return np.asarray(r.reshape(8))

    return gtsam.CustomFactor(noise, keys, error)


def _right_jacobian_inv(e: F64) -> F64:
    """Inverse right Jacobian of SO(3) at rotation vector e: d Log(E exp(d)) / d d."""
    th = float(np.linalg.norm(e))
    Kx = skew(e)
    if th < 1e-6:
        return np.eye(3) + 0.5 * Kx
    return np.eye(3) + 0.5 * Kx + (1.0 / th**2 - (1 + math.cos(th)) / (2 * th * math.sin(th))) * (Kx @ Kx)


def _tie_factor(T_SA0: F64, noise: Any, keys: list[int]) -> gtsam.CustomFactor:
    """Tag on its sheet, keys (T_WS, T_WA, kappa): (Log(R_off^T R_S^T R_A), R_S^T (t_A - t_S) - (1 + kappa) o).

    The print puts the tag at T_SA0 = (R_off, o) in the sheet's frame, scaled by 1 + kappa.
    """
    R_off, o = T_SA0[:3, :3], T_SA0[:3, 3]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[F64] | None) -> F64:
        k = this.keys()
        Sm, Am = values.atPose3(k[0]).matrix(), values.atPose3(k[1]).matrix()
        kap = float(values.atVector(k[2])[0])
        E = R_off.T @ Sm[:3, :3].T @ Am[:3, :3]
        q = Sm[:3, :3].T @ (Am[:3, 3] - Sm[:3, 3])
        e = np.concatenate([_rotvec(E), q - (1.0 + kap) * o])
        if H is not None:
            Jinv = _right_jacobian_inv(e[:3])
            HS, HA = np.zeros((6, 6)), np.zeros((6, 6))
            HS[:3, :3] = -Jinv @ Am[:3, :3].T @ Sm[:3, :3]
            HS[3:, :3] = skew(q)
            HS[3:, 3:] = -np.eye(3)
            HA[:3, :3] = Jinv
            HA[3:, 3:] = Sm[:3, :3].T @ Am[:3, :3]
            H[0], H[1], H[2] = HS, HA, np.concatenate([np.zeros(3), -o]).reshape(6, 1)
        return e

    return gtsam.CustomFactor(noise, keys, error)


@dataclass
class _Layout:
    """Problem structure beyond the observations: nominal tag and sheet poses, who is on which sheet."""

    T_WA0: F64  # (N, 4, 4) nominal tags
    sheets: list[Sheet]
    sheet_of: NDArray[np.int64]  # (N,) sheet index or -1
    scale_of: NDArray[np.int64]  # (N,) the sheet whose print scale the tag's size takes, or -1
    T_WS0: F64  # (S, 4, 4) nominal sheets: centroid of their tags, the first tag's rotation
    sigmas: list[Sigma]  # (N,) prior per tag
    biased: bool = False  # the detector's corner bias B(0) is an unknown


def _layout(pb: Problem, tag_map: TagMap, prior: MapPrior, biased: bool = False) -> _Layout:
    index = {t: i for i, t in enumerate(pb.tag_ids)}
    T_WA0 = np.array([tag_map.tags[t].T_WA for t in pb.tag_ids])
    sheets = [s for s in prior.sheets if any(t in index for t in s.tags)]
    sheet_of = np.full(len(pb.tag_ids), -1)
    T_WS0 = np.zeros((len(sheets), 4, 4))
    for k, s in enumerate(sheets):
        members = [index[t] for t in s.tags if t in index]
        sheet_of[members] = k
        T_WS0[k] = transform(T_WA0[members[0], :3, :3], T_WA0[members, :3, 3].mean(axis=0))
    # a tag cut by a page edge lies on no sheet (its pose is free) but was printed by the same
    # printer: its size takes the print scale of the page its centre is on, as misprint lays it
    scale_of = sheet_of.copy()
    for i in np.nonzero(sheet_of < 0)[0]:
        x, y = T_WA0[i, :2, 3]
        scale_of[i] = next((k for k, s in enumerate(sheets) if s.contains(float(x), float(y))), -1)
    sigmas = [prior.of(t) for t in pb.tag_ids]
    return _Layout(T_WA0, sheets, sheet_of, scale_of, T_WS0, sigmas, biased)


def _pose_noise(s: Sigma) -> Any:
    """GTSAM Pose3 sigmas, about and along the tag's own x, y, z: tilt, tilt, rotation; position, position, height."""
    return gtsam.noiseModel.Diagonal.Sigmas(
        np.array([s.tilt, s.tilt, s.rotation_rad, s.position_m, s.position_m, s.height])
    )


def _graph(
    pb: Problem,
    lay: _Layout,
    prior: MapPrior,
    proj: Projector,
    sigma_px: float,
    opts: RefineOptions,
    released: F64,
) -> tuple[gtsam.NonlinearFactorGraph, Callable[[gtsam.Values], float]]:
    """All factors of one round (see the module docstring), and the graph's cost function.

    The cost is ``graph.error`` with the observations' part vectorised: the same number
    (tested), 0.05 s instead of 0.9 s for 10k observations called one by one.
    """
    g = gtsam.NonlinearFactorGraph()
    k = 2.0 * opts.loss_px / sigma_px  # a tag's whitened residual norm at an RMS corner error of loss_px
    m = gtsam.noiseModel.mEstimator
    robust = m.Huber.Create(k) if opts.loss == "huber" else m.Cauchy.Create(k)
    noise = gtsam.noiseModel.Robust.Create(robust, gtsam.noiseModel.Isotropic.Sigma(8, sigma_px))
    for j in range(len(pb.frame_of)):
        i = int(pb.tag_of[j])
        s = int(lay.scale_of[i])
        keys = [X(int(pb.frame_of[j])), A(i)] + ([K(s)] if s >= 0 else []) + ([B(0)] if lay.biased else [])
        obs = (pb.U[j], None if pb.W is None else pb.W[j], pb.local[j], pb.D[j])
        g.add(_obs_factor(proj, obs, noise, keys, s >= 0))
    rest = gtsam.NonlinearFactorGraph()
    if lay.biased:
        bias = gtsam.noiseModel.Isotropic.Sigma(1, opts.corner_bias_sigma_px)
        rest.add(gtsam.PriorFactorVector(B(0), np.zeros(1), bias))
    tie = _pose_noise(prior.tie)
    for i, T0 in enumerate(lay.T_WA0):
        if released[i]:
            continue
        s = int(lay.sheet_of[i])
        if s < 0:
            rest.add(gtsam.PriorFactorPose3(A(i), gtsam.Pose3(T0), _pose_noise(lay.sigmas[i])))
        else:
            rest.add(_tie_factor(invert(lay.T_WS0[s]) @ T0, tie, [S(s), A(i), K(s)]))
    scale = gtsam.noiseModel.Isotropic.Sigma(1, prior.scale_sigma)
    for s, T0 in enumerate(lay.T_WS0):
        sig = _pose_noise(prior.of_sheet(lay.sheets[s].name))
        rest.add(gtsam.PriorFactorPose3(S(s), gtsam.Pose3(T0), sig))
        rest.add(gtsam.PriorFactorVector(K(s), np.zeros(1), scale))
    g.push_back(rest)
    F, N, Sn = len(pb.stamps), len(pb.tag_ids), len(lay.T_WS0)

    def cost(values: gtsam.Values) -> float:
        T_WC, T_WA = _poses(values, X, F), _poses(values, A, N)
        r = _obs_residuals(pb, proj, T_WC, T_WA, lay, _kappas(values, Sn), _bias(values, lay)) / sigma_px
        n = np.sqrt((r * r).sum(axis=(1, 2)))
        if opts.loss == "huber":
            rho = np.where(n <= k, 0.5 * n * n, k * n - 0.5 * k * k)
        else:
            rho = 0.5 * k * k * np.log1p((n / k) ** 2)
        return float(rho.sum()) + rest.error(values)

    return g, cost


def _initial_values(pb: Problem, lay: _Layout) -> gtsam.Values:
    v = gtsam.Values()
    for f, T in enumerate(pb.T_CW0):
        v.insert(X(f), gtsam.Pose3(invert(T)))
    for i, T in enumerate(lay.T_WA0):
        v.insert(A(i), gtsam.Pose3(T))
    for s, T in enumerate(lay.T_WS0):
        v.insert(S(s), gtsam.Pose3(T))
        v.insert(K(s), np.zeros(1))
    if lay.biased:
        v.insert(B(0), np.zeros(1))
    return v


def _poses(values: gtsam.Values, key: Callable[[int], int], n: int) -> F64:
    return np.array([values.atPose3(key(i)).matrix() for i in range(n)]).reshape(-1, 4, 4)


def _obs_residuals(
    pb: Problem,
    proj: Projector,
    T_WC: F64,
    T_WA: F64,
    lay: _Layout | None = None,
    kappa: F64 | None = None,
    bias_px: float = 0.0,
) -> F64:
    """Raw-pixel corner residuals (K, 4, 2) of every observation at these poses (sheet scales, corner bias)."""
    T_CW = np.array([invert(T) for T in T_WC])
    T_CA = T_CW[pb.frame_of] @ T_WA[pb.tag_of]
    local = pb.local
    if lay is not None and kappa is not None and len(kappa):
        s = lay.scale_of[pb.tag_of]
        local = local * (1.0 + np.where(s >= 0, kappa[np.maximum(s, 0)], 0.0))[:, None, None]
    Xc = np.einsum("kij,kcj->kci", T_CA[:, :3, :3], local) + T_CA[:, None, :3, 3]
    W = None if pb.W is None else pb.W.reshape(-1, 2, 2)
    r, _ = proj.residuals(np.eye(3), np.zeros(3), Xc.reshape(-1, 3), pb.U.reshape(-1, 2), W)
    return r.reshape(-1, 4, 2) + bias_px * pb.D


def _on_sheet(T_WS: F64, kappa: float, T_WS0: F64, T_WA0: F64) -> F64:
    """Where the print puts a tag (nominal pose T_WA0) on its sheet laid at T_WS, scaled by 1 + kappa."""
    T_SA = invert(T_WS0) @ T_WA0
    T_SA[:3, 3] *= 1.0 + kappa
    return T_WS @ T_SA


def _excess(lay: _Layout, prior: MapPrior, T_WA: F64, T_WS: F64, kappa: F64) -> F64:
    """Per tag: sigmas between its refined position and its prior (free tag) or its sheet's (tied).

    Position only: a re-stuck tag moves; a small tag's tilt, on the other hand, is pulled
    by fractions of a degree by corner biases (seen on rendered frames: S tags 0.5-0.9 deg
    off their sheet at 0.1 deg tie sigma, with their positions within 1.5 mm).
    """
    out = np.zeros(len(T_WA))
    for i, T in enumerate(T_WA):
        s = int(lay.sheet_of[i])
        if s < 0:
            ref, sig = lay.T_WA0[i], lay.sigmas[i]
        else:
            ref, sig = _on_sheet(T_WS[s], float(kappa[s]), lay.T_WS0[s], lay.T_WA0[i]), prior.tie
        out[i] = float(np.linalg.norm(T[:3, 3] - ref[:3, 3])) / sig.position_m
    return out


def _kappas(values: gtsam.Values, n: int) -> F64:
    return np.array([float(values.atVector(K(s))[0]) for s in range(n)])


def _bias(values: gtsam.Values, lay: _Layout) -> float:
    """The detector's outward corner bias (px) in ``values`` (0 when it is not estimated)."""
    return float(values.atVector(B(0))[0]) if lay.biased else 0.0


def _estimate_sigma(r: F64) -> float:
    """Corner noise (px per axis) from residuals (K, 4, 2): RMS over observations within 3x the median."""
    rms = np.sqrt((r * r).sum(axis=2).mean(axis=1))
    inl = rms <= 3.0 * float(np.median(rms))
    return max(0.02, float(np.sqrt(np.mean(r[inl] ** 2))))


def _damping(values: gtsam.Values, lam: float) -> gtsam.GaussianFactorGraph:
    """Levenberg-Marquardt's isotropic damping: sqrt(lam) I on every unknown (as GTSAM's LM)."""
    g = gtsam.GaussianFactorGraph()
    zero, keys = values.zeroVectors(), values.keys()  # a KeyVector: Values itself does not iterate
    for key in keys:
        d = len(zero.at(key))
        g.add(
            gtsam.JacobianFactor(
                key, math.sqrt(lam) * np.eye(d), np.zeros(d), gtsam.noiseModel.Unit.Create(d)
            )
        )
    return g


def _solve(
    problem: tuple[gtsam.NonlinearFactorGraph, Callable[[gtsam.Values], float]],
    values: gtsam.Values,
    opts: RefineOptions,
    cap: int,
    n_tags: int,
) -> tuple[gtsam.Values, int, bool]:
    """Levenberg-Marquardt on GTSAM's linearisation and sparse elimination: (values, iterations, converged).

    The loop is here rather than in gtsam.LevenbergMarquardtOptimizer because GTSAM hands a
    Python factor a copy of all the values when its optimizer calls it (a few thousand
    poses copied per observation: 8 of a round's 10 CPU seconds on the seed map), and the
    values object itself when the call comes from Python. Same steps: isotropic damping
    (initial 1e-5, x10 on a rejected step, /10 on an accepted one), COLAMD ordering.

    Converged: no tag moved more than ``step_tol_m`` in the last step, the cost fell by
    less than ``relative_tol`` of itself, or no damping finds a lower cost. The map is the
    result, so its step is the criterion: on the seed map the third iteration changes the
    cost by 1e-3 but the tags by 0.01 mm, the fourth by 1e-8 (measured).
    """
    graph, cost = problem
    lam, err = 1e-5, cost(values)
    lin = graph.linearize(values)
    order = gtsam.Ordering.ColamdGaussianFactorGraph(lin)
    for it in range(1, cap + 1):
        while True:
            damped = lin.clone()
            damped.push_back(_damping(values, lam))
            new = values.retract(damped.optimize(order))
            new_err = cost(new)
            if new_err < err:
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
            if lam > 1e8:
                return values, it, True
        step = float(np.abs(_poses(new, A, n_tags)[:, :3, 3] - _poses(values, A, n_tags)[:, :3, 3]).max())
        values, fell, err = new, err - new_err, new_err
        if step < opts.step_tol_m or fell <= opts.relative_tol * (err + fell):
            return values, it, True
        lin = graph.linearize(values)
    return values, cap, False


# the least margin (px) ``border_margin`` leaves at the image border, for the smallest tags
BORDER_MIN_PX: Final = 2.0


def off_border(frames: Frames, width: int, height: int, margin: float) -> tuple[Frames, int]:
    """``frames`` without the tags that have a corner near the image border; (frames, tags left out).

    Near: closer than ``margin`` times the tag's width in the image (the larger span of its
    corners in x and y), and at least BORDER_MIN_PX. ``margin`` 0 keeps every tag.
    """
    if margin <= 0:
        return frames, 0
    out: Frames = []
    left = 0
    for stamp, tags in frames:
        kept = []
        for tid, c in tags:
            lo, hi = c.min(axis=0), c.max(axis=0)
            m = max(BORDER_MIN_PX, margin * float((hi - lo).max()))
            if lo[0] >= m and lo[1] >= m and hi[0] <= width - 1 - m and hi[1] <= height - 1 - m:
                kept.append((tid, c))
        left += len(tags) - len(kept)
        out.append((stamp, kept))
    return out, left


def subsample(frames: Frames, max_frames: int) -> list[int]:
    """Indices of at most ``max_frames`` frames evenly spread in order (all when 0)."""
    n = len(frames)
    if max_frames <= 0 or n <= max_frames:
        return list(range(n))
    return sorted({int(v) for v in np.linspace(0, n - 1, max_frames).round()})


def keyframes(frames: Frames, opts: RefineOptions) -> list[int]:
    """Indices of the frames that bring new views, at most ``max_frames`` (evenly thinned).

    All frames when there are no more than ``max_frames``.

    A frame is kept when the tags it shares with the last frame kept have moved by
    ``min_motion_px`` (median of their centres) or it shares fewer than half of its tags,
    and one of its tags has fewer than ``views_per_tag`` kept views. A hovering or slow
    camera adds nothing; a tag seen only at the map's edge keeps every view of it. When
    fewer frames than ``max_frames`` qualify (a small map: TagSLAM test_17's 3 tags have 40
    views each after 40 frames), the budget is filled with the others, evenly spread.
    """
    if opts.max_frames <= 0 or len(frames) <= opts.max_frames:
        return list(range(len(frames)))  # within the budget: every frame is a view
    count: dict[int, int] = {}
    last: dict[int, F64] = {}
    kept: list[int] = []
    for i, (_s, tags) in enumerate(frames):
        centres = {int(t): np.asarray(c, dtype=np.float64).reshape(4, 2).mean(axis=0) for t, c in tags}
        if not centres or all(count.get(t, 0) >= opts.views_per_tag for t in centres):
            continue
        common = [t for t in centres if t in last]
        if 2 * len(common) >= len(centres):
            motion = float(np.median([np.linalg.norm(centres[t] - last[t]) for t in common]))
            if motion < opts.min_motion_px:
                continue
        kept.append(i)
        last = centres
        for t in centres:
            count[t] = count.get(t, 0) + 1
    if len(kept) <= opts.max_frames:  # budget left: the other frames, evenly spread, fill it
        chosen = set(kept)
        rest = [i for i in range(len(frames)) if i not in chosen]
        fill = subsample([frames[i] for i in rest], opts.max_frames - len(kept))
        return sorted(kept + [rest[j] for j in fill])
    return [kept[j] for j in subsample([frames[k] for k in kept], opts.max_frames)]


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
    keep = keyframes(frames, opts) if opts.keyframes else subsample(frames, opts.max_frames)
    frames = [frames[i] for i in keep]
    say(
        f"initialising {len(keep)} of {len(detections)} frames "
        f"({'keyframes' if opts.keyframes else 'evenly spread'}) with multitag on the nominal map"
    )
    frames, border_left = off_border(frames, camera.width, camera.height, opts.border_margin)
    if border_left:
        say(f"left out {border_left} tag observations with a corner near the image border")
    T_CW, est = initial_cameras(tag_map, camera, [detections[i] for i in keep])
    if not T_CW:
        raise RefineError("multitag found no pose in any frame: wrong camera, map or recording?")
    pb = build_problem(tag_map, camera, frames, T_CW, est)
    lay = _layout(pb, tag_map, prior, opts.corner_bias)
    proj = Projector(camera.K)
    F, N, Sn = len(pb.stamps), len(pb.tag_ids), len(lay.sheets)
    say(
        f"{F} frames ({pb.dropped_frames} without an initial pose), {len(pb.frame_of)} tag observations, "
        f"{N} tags, {Sn} sheets: {6 * (F + N + Sn) + Sn + lay.biased} unknowns"
    )
    values = _initial_values(pb, lay)
    released = np.zeros(N, dtype=bool)
    # first guess of the corner noise: the initial residuals (map errors inflate it; round 2 corrects)
    r0 = _obs_residuals(pb, proj, np.array([invert(T) for T in pb.T_CW0]), lay.T_WA0)
    sigma = min(opts.sigma_px, _estimate_sigma(r0))
    for rnd in range(1, opts.rounds + 1):
        t0 = time.perf_counter()
        graph, cost = _graph(pb, lay, prior, proj, sigma, opts, released)
        cap = opts.first_round_iterations if rnd == 1 else opts.max_iterations
        values, iters, converged = _solve((graph, cost), values, opts, cap, N)
        T_WA, T_WS, kap = _poses(values, A, N), _poses(values, S, Sn), _kappas(values, Sn)
        r = _obs_residuals(pb, proj, _poses(values, X, F), T_WA, lay, kap, _bias(values, lay))
        new_sigma = _estimate_sigma(r)
        new = (_excess(lay, prior, T_WA, T_WS, kap) > opts.moved_sigmas) & ~released
        say(
            f"round {rnd}: sigma {sigma:.3f} px, {iters} iterations{'' if converged else ' (capped)'}, "
            f"{time.perf_counter() - t0:.1f} s, corner RMS {float(np.sqrt((r * r).sum(axis=2).mean())):.3f} px"
            + (f", corner bias {_bias(values, lay):+.4f} px" if lay.biased else "")
            + (f"; moved: {', '.join(str(pb.tag_ids[i]) for i in np.nonzero(new)[0])}" if new.any() else "")
        )
        changed = bool(new.any()) or abs(new_sigma / sigma - 1.0) >= 0.2
        if (converged and not changed) or rnd == opts.rounds:
            break
        released |= new
        sigma = new_sigma if changed else sigma
    res = _result(pb, lay, proj, graph, values, tag_map, opts, released | new)
    res.rounds, res.sigma_px, res.seconds = rnd, sigma, time.perf_counter() - wall
    res.border_left_out = border_left
    return res


def _marginals(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_tags: int, n_sheets: int, biased: bool = False
) -> tuple[F64, F64, float]:
    """Marginal covariances (GTSAM's local rotation, translation) of every tag and sheet: (N, 6, 6), (S, 6, 6).

    Third: the variance of the corner bias (px^2; NaN when ``biased`` is False: not estimated).

    The same numbers as gtsam.Marginals (1e-8 relative on TagSLAM test_16), computed on the reduced system:
    the cameras (each in its own factors only) are eliminated block by block (Schur
    complement), the tag and sheet information S is factored densely (S = L L^T) and the
    diagonal blocks of S^-1 = L^-T L^-1 are the column blocks of L^-1 dotted with
    themselves. gtsam.Marginals eliminated the ~4k-unknown root clique once per tag
    (0.12 s a tag, 76 s for the 664 tags of the seed map; this: 15 s, load 8).
    Columns of GTSAM's sparse Jacobian come in key order: tags A, the bias B, scales K, sheets S,
    cameras X.
    """
    from scipy import linalg, sparse

    ij = graph.linearize(values).sparseJacobian_()
    J = sparse.csc_matrix((ij[2], (ij[0].astype(np.int64) - 1, ij[1].astype(np.int64) - 1)))
    nb = int(biased)
    nL = 6 * n_tags + nb + 7 * n_sheets
    n = J.shape[1] - 1  # the last column is the right-hand side
    J = J[:, :n]
    H = (J.T @ J).tocsr()
    F = (n - nL) // 6
    Hcc = H[nL:, nL:].toarray().reshape(F, 6, F, 6)[np.arange(F), :, np.arange(F), :]
    Hlc = H[:nL, nL:]
    Sm = (
        H[:nL, :nL].toarray()
        - (Hlc @ sparse.block_diag(list(np.linalg.inv(Hcc)), format="csr") @ Hlc.T).toarray()
    )
    L, info = linalg.lapack.dpotrf(Sm, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        raise RefineError("the refined map is not determined (a tag or sheet without enough views or prior)")
    Li, info = linalg.lapack.dtrtri(L, lower=1, overwrite_c=1)

    def blocks(start: int, count: int) -> F64:
        C = Li[:, start : start + 6 * count].reshape(nL, count, 6)
        return np.einsum("kna,knb->nab", C, C)

    var_b = float(Li[:, 6 * n_tags] @ Li[:, 6 * n_tags]) if biased else math.nan
    return blocks(0, n_tags), blocks(6 * n_tags + nb + n_sheets, n_sheets), var_b


def _world_cov(C_local: F64, R: F64) -> F64:
    """GTSAM's Pose3 marginal (rot, trans in the tag frame) as (position, rotation) in map axes."""
    P = np.zeros((6, 6))
    P[:3, 3:] = R  # world position <- local translation
    P[3:, :3] = R  # world rotation <- local rotation
    return P @ C_local @ P.T


def _angle_deg(R: F64) -> float:
    return math.degrees(float(np.linalg.norm(_rotvec(R))))


def _result(
    pb: Problem,
    lay: _Layout,
    proj: Projector,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    tag_map: TagMap,
    opts: RefineOptions,
    moved: NDArray[np.bool_],
) -> RefineResult:
    F, N, Sn = len(pb.stamps), len(pb.tag_ids), len(lay.sheets)
    T_WC, T_WA, T_WS = _poses(values, X, F), _poses(values, A, N), _poses(values, S, Sn)
    kap = _kappas(values, Sn)
    r = _obs_residuals(pb, proj, T_WC, T_WA, lay, kap, _bias(values, lay))
    rms_obs = np.sqrt((r * r).sum(axis=2).mean(axis=1))
    C_tags, C_sheets, var_b = _marginals(graph, values, N, Sn, lay.biased)
    cov = np.array([_world_cov(C_tags[i], T_WA[i, :3, :3]) for i in range(N)])
    n_obs = np.bincount(pb.tag_of, minlength=N)
    new_tags: dict[int, Tag] = {t.id: t for t in tag_map}
    tags: dict[int, TagResult] = {}
    for i, tid in enumerate(pb.tag_ids):
        s, k = int(lay.sheet_of[i]), int(lay.scale_of[i])
        size = tag_map.tags[tid].size * (1.0 + (kap[k] if k >= 0 else 0.0))  # the print scale, measured
        new_tags[tid] = Tag(id=tid, size=float(size), T_WA=T_WA[i])
        obs = rms_obs[pb.tag_of == i]
        tags[tid] = TagResult(
            id=tid,
            frames=int(n_obs[i]),
            shift_m=T_WA[i, :3, 3] - lay.T_WA0[i, :3, 3],
            rotation_deg=_angle_deg(T_WA[i, :3, :3] @ lay.T_WA0[i, :3, :3].T),
            sigma_position_m=np.sqrt(np.diag(cov[i])[:3]),
            sigma_rotation_deg=np.degrees(np.sqrt(np.diag(cov[i])[3:])),
            cov=cov[i],
            rms_px=float(np.sqrt(np.mean(obs**2))) if len(obs) else float("nan"),
            sheet=lay.sheets[s].name if s >= 0 else None,
            moved=bool(moved[i]),
            inconsistent=bool(len(obs) and np.median(obs) > opts.inconsistent_px),
        )
    sheets = _sheet_results(lay, pb, (T_WS, kap), n_obs, C_sheets, new_tags, tag_map)
    return RefineResult(
        tag_map=build_map(new_tags.values(), family=tag_map.family, frame=tag_map.frame, source="refined"),
        tags=tags,
        sheets=sheets,
        T_WC={s: T_WC[f] for f, s in enumerate(pb.stamps)},
        rms_px=float(np.sqrt(np.mean(rms_obs**2))),
        frames=F,
        observations=len(pb.frame_of),
        unknowns=6 * (F + N + Sn) + Sn,
        factors=int(graph.size()),
        dropped_frames=pb.dropped_frames,
        corner_bias_px=_bias(values, lay) if lay.biased else None,
        corner_bias_sigma_px=math.sqrt(var_b) if lay.biased else None,
    )


def _sheet_results(
    lay: _Layout,
    pb: Problem,
    sheet_state: tuple[F64, F64],
    n_obs: NDArray[np.int64],
    C_sheets: F64,
    new_tags: dict[int, Tag],
    tag_map: TagMap,
) -> dict[str, SheetResult]:
    """Per sheet: its rigid correction and print scale; its unobserved tags follow it."""
    T_WS, kap = sheet_state
    out: dict[str, SheetResult] = {}
    index = {t: i for i, t in enumerate(pb.tag_ids)}
    for k, sh in enumerate(lay.sheets):
        for tid in sh.tags:
            if tid in tag_map.tags and tid not in index:
                t0 = tag_map.tags[tid]
                T = _on_sheet(T_WS[k], float(kap[k]), lay.T_WS0[k], t0.T_WA)
                new_tags[tid] = Tag(id=tid, size=t0.size * (1.0 + float(kap[k])), T_WA=T)
        members = lay.sheet_of == k
        C = _world_cov(C_sheets[k], T_WS[k, :3, :3])
        out[sh.name] = SheetResult(
            name=sh.name,
            tags=int(members.sum()),
            observations=int(n_obs[members].sum()),
            shift_m=T_WS[k, :3, 3] - lay.T_WS0[k, :3, 3],
            rotation_deg=_angle_deg(T_WS[k, :3, :3] @ lay.T_WS0[k, :3, :3].T),
            scale=1.0 + float(kap[k]),
            sigma_position_m=np.sqrt(np.diag(C)[:3]),
        )
    return out


def _positive(doc: dict[str, Any], key: str, default: float, where: str) -> float:
    v = doc.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise MapError(f"{where}: {key} must be a positive number, got {v!r}")
    return float(v)


def _sigma(doc: dict[str, Any], base: Sigma, where: str, prefix: str = "sigma_") -> Sigma:
    """The Sigma of ``{PREFIXposition_m, PREFIXrotation_deg, PREFIXtilt_deg, PREFIXheight_m}``, ``base``'s where absent."""
    p = prefix
    tilt = doc.get(f"{p}tilt_deg", None if base.tilt_rad is None else math.degrees(base.tilt_rad))
    height = doc.get(f"{p}height_m", base.height_m)
    return Sigma(
        _positive(doc, f"{p}position_m", base.position_m, where),
        math.radians(_positive(doc, f"{p}rotation_deg", math.degrees(base.rotation_rad), where)),
        None if tilt is None else math.radians(_positive({f"{p}tilt_deg": tilt}, f"{p}tilt_deg", 1.0, where)),
        None if height is None else _positive({f"{p}height_m": height}, f"{p}height_m", 1.0, where),
    )


def prior_from_doc(extra: dict[str, Any], tag_map: TagMap, source: str = "<map>") -> MapPrior:
    """A MapPrior from a map file's ``prior`` and ``sheets`` blocks (defaults when absent).

    ``prior: {sigma_position_m: 0.005, sigma_rotation_deg: 1.0, sigma_tilt_deg: 0.02,
    sigma_height_m: 0.0005, tie_position_m: 0.0005, tie_rotation_deg: 0.1, tags: {ID: {sigma_position_m: ..., sigma_rotation_deg: ...}},
    sheets: {NAME: {sigma_position_m: ..., sigma_rotation_deg: ...}}}`` (``tags`` and
    ``sheets``: measured anchors, or any tag or sheet laid better or worse than the default)
    """
    doc = extra.get("prior") or {}
    where = f"{source}: prior"
    if not isinstance(doc, dict):
        raise MapError(f"{where}: expected a mapping")
    base = MapPrior()
    default = _sigma(doc, base.default, where)
    tie = _sigma(doc, base.tie, where, "tie_")
    tags: dict[int, Sigma] = {}
    for tid, entry in (doc.get("tags") or {}).items():
        if not isinstance(tid, int) or tid not in tag_map or not isinstance(entry, dict):
            raise MapError(f"{where}: tags: {tid!r} is not a tag of the map with a mapping of sigmas")
        tags[tid] = _sigma(entry, default, f"{where}: tags: {tid}")
    sheets = sheets_from_doc(extra.get("sheets"), source, tag_map.ids())
    names = {s.name for s in sheets}
    sheet_sigmas: dict[str, Sigma] = {}
    for name, entry in (doc.get("sheets") or {}).items():
        if name not in names or not isinstance(entry, dict):
            raise MapError(f"{where}: sheets: {name!r} is not a sheet of the map with a mapping of sigmas")
        sheet_sigmas[name] = _sigma(entry, default, f"{where}: sheets: {name}")
    return MapPrior(default=default, tags=tags, sheets=sheets, tie=tie, sheet_sigmas=sheet_sigmas)


def prior_to_doc(prior: MapPrior) -> dict[str, Any]:
    """The ``prior`` block of a MapPrior (inverse of prior_from_doc, sheets aside)."""

    def sig(s: Sigma, p: str = "sigma_") -> dict[str, float]:
        out = {f"{p}position_m": s.position_m, f"{p}rotation_deg": round(math.degrees(s.rotation_rad), 9)}
        if s.tilt_rad is not None:
            out[f"{p}tilt_deg"] = round(math.degrees(s.tilt_rad), 9)
        if s.height_m is not None:
            out[f"{p}height_m"] = s.height_m
        return out

    return {
        **sig(prior.default),
        **sig(prior.tie, "tie_"),
        "tags": {t: sig(s) for t, s in sorted(prior.tags.items())},
        "sheets": {n: sig(s) for n, s in sorted(prior.sheet_sigmas.items())},
    }
