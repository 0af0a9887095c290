"""Tag poses from corners: IPPE for squares (both solutions), Gauss-Newton refinement, batched.

The one tag-pose module of tagvio: the detector service, ``tagvio estimate``, the synthetic
detections and multitag all make their per-tag poses T_CA here, so the estimator is tested
on exactly the poses the live detector publishes.

Pipeline for N tags at once (:func:`tag_poses`):

1. corners (OpenCV-convention pixels, the C library's det->p order) -> ideal normalized
   coordinates and undistorted pixels in the same K (:func:`undistort_corners`);
2. both solutions of the planar ambiguity by IPPE [1] (:func:`ippe_square`, the square
   special case OpenCV calls SOLVEPNP_IPPE_SQUARE);
3. a few Gauss-Newton steps on the pixel reprojection error (:func:`refine_poses`);
4. best first by RMS reprojection error, ``ambiguity_ratio = err_best / err_alt`` (near 0:
   clear; near 1: ambiguous), with an optional floor.

Object points are :func:`tagvio.tagmap.tag_corners_local` (det->p order: (-s/2, s/2),
(s/2, s/2), (s/2, -s/2), (-s/2, -s/2) in the tag frame x right, y down, z into the tag),
exactly the order SOLVEPNP_IPPE_SQUARE requires; the tests compare with
``cv2.solvePnPGeneric``.

[1] T. Collins, A. Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.geometry import exp_so3_batch, rot_to_quat_batch

__all__ = [
    "TagPoses",
    "corner_poses",
    "ippe_square",
    "refine_poses",
    "tag_poses",
    "undistort_corners",
]

F64 = NDArray[np.float64]

# Unit tag corners (tag_corners_local(2)[:, :2]): the C library's det->p order.
_UNIT = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
_UNIT3 = np.concatenate([_UNIT, np.zeros((4, 1))], axis=1)  # tag_corners_local(2)
_FLIP = np.array([1.0, 1.0, -1.0])


def _homographies(xn: F64) -> tuple[F64, ...]:
    """Entries h00..h21 (h22 = 1) of the homographies mapping the unit tag corners to ``xn``.

    Closed form of the square-to-quad map (Heckbert 1989, "Fundamentals of texture mapping",
    section 2.2.3) composed with the affine map from the unit tag corners _UNIT to the unit
    square; each entry is an (N,) array.
    """
    x0, x1, x2, x3 = xn[:, 0, 0], xn[:, 1, 0], xn[:, 2, 0], xn[:, 3, 0]
    y0, y1, y2, y3 = xn[:, 0, 1], xn[:, 1, 1], xn[:, 2, 1], xn[:, 3, 1]
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    a, b, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    # unit square (u, v) = ((X + 1) / 2, (1 - Y) / 2): H_unit = H_sq @ [[.5, 0, .5], [0, -.5, .5], [0, 0, 1]]
    w = 0.5 * (g + h) + 1.0
    return (
        0.5 * a / w,
        -0.5 * b / w,
        (0.5 * (a + b) + c) / w,
        0.5 * d / w,
        -0.5 * e / w,
        (0.5 * (d + e) + f) / w,
        0.5 * g / w,
        -0.5 * h / w,
    )


def ippe_square(xn: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Both IPPE poses of unit squares (corners _UNIT, half-size 1) from normalized image corners.

    IPPE [1]: the homography H from the tag plane to the normalized image gives, at the tag
    centre, the image point v and the 2x2 Jacobian J; the two rotations consistent with J
    differ by a reflection about the viewing ray (the planar ambiguity). Each translation
    is the linear least-squares fit of the corners given its rotation. Same algebra as
    OpenCV's ``IPPE::PoseSolver::solveCanonicalForm`` / ``computeRotations`` (the tests
    compare with ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)``), vectorised over tags.

    Args:
        xn: (N, 4, 2) ideal normalized image coordinates (distortion removed) of the
            corners in det->p order.

    Returns:
        R: (N, 2, 3, 3) rotations R_CA of the two solutions (not sorted).
        t: (N, 2, 3) translations for a tag of half-size 1 (scale by size/2 for metres).
        ok: (N,) False where the quad is degenerate (results there are meaningless).
    """
    n = xn.shape[0]
    with np.errstate(all="ignore"):
        h00, h01, p, h10, h11, q, h20, h21 = _homographies(xn)
        # Jacobian of the homography at the tag centre
        j00, j01 = h00 - h20 * p, h01 - h21 * p
        j10, j11 = h10 - h20 * q, h11 - h21 * q
        # Rv: rotation taking the z axis onto the ray (p, q, 1) (OpenCV rotateVec2ZAxis, transposed)
        nrm = np.sqrt(p * p + q * q + 1.0)
        ax, ay, az = p / nrm, q / nrm, 1.0 / nrm
        d = 1.0 / (1.0 + az)
        Rv = np.empty((n, 3, 3))
        Rv[:, 0, 0] = rv00 = 1.0 - ax * ax * d
        Rv[:, 0, 1] = rv01 = -ax * ay * d
        Rv[:, 0, 2] = ax
        Rv[:, 1, 0] = rv10 = rv01
        Rv[:, 1, 1] = rv11 = 1.0 - ay * ay * d
        Rv[:, 1, 2] = ay
        Rv[:, 2, 0] = rv20 = -ax
        Rv[:, 2, 1] = rv21 = -ay
        Rv[:, 2, 2] = 1.0 - (ax * ax + ay * ay) * d
        # B = [I | -v] Rv[:, :2]; A = B^-1 J
        b00, b01 = rv00 - p * rv20, rv01 - p * rv21
        b10, b11 = rv10 - q * rv20, rv11 - q * rv21
        dt = 1.0 / (b00 * b11 - b01 * b10)
        a00 = dt * (b11 * j00 - b01 * j10)
        a01 = dt * (b11 * j01 - b01 * j11)
        a10 = dt * (b00 * j10 - b10 * j00)
        a11 = dt * (b00 * j11 - b10 * j01)
        ata00 = a00 * a00 + a01 * a01
        ata01 = a00 * a10 + a01 * a11
        ata11 = a10 * a10 + a11 * a11
        gamma = np.sqrt(0.5 * (ata00 + ata11 + np.sqrt((ata00 - ata11) ** 2 + 4.0 * ata01 * ata01)))
        r00, r01, r10, r11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
        b0 = np.sqrt(np.maximum(0.0, 1.0 - r00 * r00 - r10 * r10))
        b1 = np.sqrt(np.maximum(0.0, 1.0 - r01 * r01 - r11 * r11))
        np.negative(b1, out=b1, where=r00 * r01 + r10 * r11 > 0.0)
        M = np.empty((n, 3, 3))
        M[:, 0, 0], M[:, 0, 1], M[:, 0, 2] = r00, r01, r10 * b1 - b0 * r11
        M[:, 1, 0], M[:, 1, 1], M[:, 1, 2] = r10, r11, b0 * r01 - r00 * b1
        M[:, 2, 0], M[:, 2, 1], M[:, 2, 2] = b0, b1, r00 * r11 - r01 * r10
        # second solution: Rv diag(1, 1, -1) M diag(1, 1, -1) (b0, b1 negated)
        R = np.empty((n, 2, 3, 3))
        R[:, 0] = Rv @ M
        R[:, 1] = ((Rv * _FLIP) @ M) * _FLIP
        # translation: least squares of u (Pz + tz) = Px + tx, v (Pz + tz) = Py + ty over the corners
        P = R[:, :, :, :2] @ _UNIT.T  # (N, 2, 3, 4) rotated corners
        uu = xn[:, None, :, 0]
        vv = xn[:, None, :, 1]
        bx = (uu * P[:, :, 2] - P[:, :, 0]).sum(axis=2)
        by = (vv * P[:, :, 2] - P[:, :, 1]).sum(axis=2)
        bz = -(uu * (uu * P[:, :, 2] - P[:, :, 0]) + vv * (vv * P[:, :, 2] - P[:, :, 1])).sum(axis=2)
        su = xn[:, :, 0].sum(axis=1)[:, None]
        sv = xn[:, :, 1].sum(axis=1)[:, None]
        suv = (xn * xn).sum(axis=(1, 2))[:, None]
        # normal equations [[4, 0, -su], [0, 4, -sv], [-su, -sv, suv]] t = (bx, by, bz), by elimination
        tz = (bz + (su * bx + sv * by) / 4.0) / (suv - (su * su + sv * sv) / 4.0)
        t = np.empty((n, 2, 3))  # (filled in place: np.stack costs several elementwise ops)
        t[:, :, 0], t[:, :, 1], t[:, :, 2] = (bx + su * tz) / 4.0, (by + sv * tz) / 4.0, tz
        ok = np.isfinite(R).all(axis=(1, 2, 3)) & np.isfinite(t).all(axis=(1, 2)) & (gamma > 1e-12)
        ok &= (t[:, :, 2] > 0.0).all(axis=1)
    return R, t, ok


def refine_poses(R: F64, t: F64, obj: F64, obs: F64, K: F64, iters: int = 2) -> tuple[F64, F64, F64]:
    """Gauss-Newton refinement of poses on the pixel reprojection error, vectorised over poses.

    IPPE's rotation comes from the homography's Jacobian at the tag centre; it is close to,
    not at, the reprojection-error minimum (near a frontal view its tilt can be several
    degrees short). A few Gauss-Newton steps (left perturbation R <- exp([w]x) R,
    t <- t + dt; Levenberg damping 1e-9 relative) bring each solution to its local
    minimum, as the library's orthogonal iteration or cv2.SOLVEPNP_ITERATIVE would.

    Args:
        R: (M, 3, 3) rotations R_CA.
        t: (M, 3) translations, m.
        obj: (M, 4, 3) or (4, 3) object points in the tag frame, m.
        obs: (M, 4, 2) observed undistorted pixels.
        K: (3, 3) intrinsics.
        iters: Gauss-Newton iterations (0 = none).

    Returns:
        R, t refined, and (M,) RMS corner distance in px after refinement.
    """
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    m = R.shape[0]
    ou, ov = obs[:, :, 0], obs[:, :, 1]
    for it in range(iters + 1):
        a = obj @ R.transpose(0, 2, 1)  # (M, 4, 3) rotated corners R X
        P = a + t[:, None, :]
        iz = 1.0 / P[:, :, 2]
        x = P[:, :, 0] * iz
        y = P[:, :, 1] * iz
        fxy = fx * x + s * y
        fyy = fy * y
        ru = fxy + cx - ou
        rv = fyy + cy - ov
        if it == iters:
            return R, t, np.sqrt((ru * ru + rv * rv).mean(axis=1))
        # gradients of u and v w.r.t. P; w.r.t. the rotation (left perturbation) a x g
        gu0, gu1, gu2 = fx * iz, s * iz, -fxy * iz
        gv1, gv2 = fy * iz, -fyy * iz
        a0, a1, a2 = a[:, :, 0], a[:, :, 1], a[:, :, 2]
        J4: F64 = np.empty((m, 4, 2, 6))
        J4[:, :, 0, 0] = a1 * gu2 - a2 * gu1
        J4[:, :, 0, 1] = a2 * gu0 - a0 * gu2
        J4[:, :, 0, 2] = a0 * gu1 - a1 * gu0
        J4[:, :, 0, 3] = gu0
        J4[:, :, 0, 4] = gu1
        J4[:, :, 0, 5] = gu2
        J4[:, :, 1, 0] = a1 * gv2 - a2 * gv1
        J4[:, :, 1, 1] = -a0 * gv2
        J4[:, :, 1, 2] = a0 * gv1
        J4[:, :, 1, 3] = 0.0
        J4[:, :, 1, 4] = gv1
        J4[:, :, 1, 5] = gv2
        J = J4.reshape(m, 8, 6)
        r4 = np.empty((m, 4, 2))
        r4[:, :, 0] = ru
        r4[:, :, 1] = rv
        r = r4.reshape(m, 8, 1)
        Jt = J.transpose(0, 2, 1)
        JtJ = Jt @ J
        diag = JtJ.reshape(m, 36)[:, ::7]  # (a view: the damping touches the diagonal only)
        diag += 1e-9 * np.trace(JtJ, axis1=1, axis2=2)[:, None]
        delta = cast(F64, -np.linalg.solve(JtJ, Jt @ r)[:, :, 0])
        R = exp_so3_batch(delta[:, :3]) @ R
        t = t + delta[:, 3:]
    raise AssertionError("unreachable")


def undistort_corners(cam: CameraModel, corners: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Ideal normalized coordinates and undistorted pixels (same K) of corners (N, 4, 2).

    Returns ``(xn, undist, bad)``; ``bad`` (N,) marks quads with a corner outside the
    model's valid field (their ``undist`` is the raw corners, their ``xn`` not finite).
    """
    n = corners.shape[0]
    flat = corners.reshape(-1, 2)
    if cam.has_distortion or cam.model == "equidistant":
        xn = cam.normalize(flat)
    else:
        xn = (flat - cam.K[:2, 2]) / np.array([cam.fx, cam.fy])
        if cam.K[0, 1] != 0.0:
            xn[:, 0] -= cam.K[0, 1] * xn[:, 1] / cam.fx
    undist_flat = np.empty_like(xn)
    undist_flat[:, 0] = xn[:, 0] * cam.fx + xn[:, 1] * cam.K[0, 1] + cam.cx
    undist_flat[:, 1] = xn[:, 1] * cam.fy + cam.cy
    undist = undist_flat.reshape(n, 4, 2)
    bad: NDArray[np.bool_] = np.asarray(~np.isfinite(undist).all(axis=(1, 2)))
    if bad.any():
        undist = np.where(bad[:, None, None], corners, undist)
    return xn.reshape(n, 4, 2), undist, bad


@dataclass(frozen=True)
class TagPoses:
    """Poses of a batch of tags: ``poses[i]`` is None where tag i has none.

    Each entry is ``([best, alt], ambiguity_ratio)`` with ``{"p", "q", "reproj_err_px"}``
    per solution (T_CA: p in m, q = [w, x, y, z]); ``failed`` counts the tags asked for
    whose poses failed (degenerate quad, behind the camera, a singular refinement).
    """

    poses: list[tuple[list[dict[str, Any]], float] | None]
    failed: int


def tag_poses(
    xn: F64,
    undist: F64,
    sizes: F64,
    want: NDArray[np.bool_],
    K: F64,
    *,
    refine_iters: int = 1,
    ambiguity_floor_px: float = 0.0,
) -> TagPoses:
    """Both refined IPPE poses, best first, of the tags ``want`` (N,) marks.

    Args:
        xn: (N, 4, 2) ideal normalized corners (:func:`undistort_corners`).
        undist: (N, 4, 2) undistorted pixels in ``K``.
        sizes: (N,) tag edge lengths, m.
        want: (N,) which tags to solve (sized, inside the camera's field).
        K: 3x3 intrinsics.
        refine_iters: Gauss-Newton iterations per solution (0 = raw IPPE).
        ambiguity_floor_px: ratio = max(err_best, floor) / max(err_alt, floor).
    """
    out: list[tuple[list[dict[str, Any]], float] | None] = [None] * len(want)
    idx = np.flatnonzero(want)
    mm = len(idx)
    if mm == 0:
        return TagPoses(out, 0)
    every = mm == len(want)
    R, t, ok = ippe_square(xn if every else xn[idx])
    obs = undist if every else undist[idx]
    with np.errstate(all="ignore"):
        if not ok.all():  # degenerate quads: any finite start, dropped below
            R = np.where(ok[:, None, None, None], R, np.eye(3))
            t = np.where(ok[:, None, None], t, np.array([0.0, 0.0, 1.0]))
        # both solutions of every tag as one batch of 2M poses, refined as tags of half-size 1
        # (the projection of a tag of half-size h at t equals that of a unit tag at t / h)
        try:
            Rr, tr, err = refine_poses(
                R.reshape(-1, 3, 3), t.reshape(-1, 3), _UNIT3, np.repeat(obs, 2, axis=0), K, refine_iters
            )
        except np.linalg.LinAlgError:  # a singular normal matrix: no poses this frame
            return TagPoses(out, mm)
        q_l = rot_to_quat_batch(Rr).reshape(mm, 2, 4).tolist()
    t = tr.reshape(mm, 2, 3) * (sizes[idx] / 2.0)[:, None, None]
    err = err.reshape(mm, 2)
    ok &= (t[:, :, 2] > 0.0).all(axis=1) & np.isfinite(err).all(axis=1)
    floor = ambiguity_floor_px
    failed = 0
    # one pass over plain lists (zip, no per-tag numpy indexing)
    for i, ok_j, (t0, t1), (q0, q1), (e0, e1) in zip(
        idx.tolist(), ok.tolist(), t.tolist(), q_l, err.tolist(), strict=True
    ):
        if not ok_j:
            failed += 1
            continue
        if e1 < e0:  # best first
            best = {"p": t1, "q": q1, "reproj_err_px": e1}
            alt = {"p": t0, "q": q0, "reproj_err_px": e0}
            eb, ea = e1, e0
        else:
            best = {"p": t0, "q": q0, "reproj_err_px": e0}
            alt = {"p": t1, "q": q1, "reproj_err_px": e1}
            eb, ea = e0, e1
        fa = max(ea, floor)
        out[i] = ([best, alt], max(eb, floor) / fa if fa > 0.0 else 1.0)
    return TagPoses(out, failed)


def corner_poses(
    cam: CameraModel, corners_undist_px: F64, size: float, *, refine_iters: int = 1
) -> list[dict[str, Any]]:
    """Both poses T_CA (best first) of one tag from its undistorted corners; [] if none.

    The one-tag form of :func:`tag_poses` (the corners are already undistorted, in ``cam.K``).
    """
    und = np.asarray(corners_undist_px, dtype=np.float64).reshape(1, 4, 2)
    xn = und.copy()
    xn[..., 1] = (und[..., 1] - cam.cy) / cam.fy
    xn[..., 0] = (und[..., 0] - cam.cx - cam.K[0, 1] * xn[..., 1]) / cam.fx
    res = tag_poses(xn, und, np.array([float(size)]), np.array([True]), cam.K, refine_iters=refine_iters)
    entry = res.poses[0]
    return [] if entry is None else entry[0]
