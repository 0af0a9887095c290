"""Tag poses from corners: IPPE for squares (both solutions), Gauss-Newton refinement, batched.

The one tag-pose module of tagvio: the detector service, ``tagvio estimate``, the synthetic
detections and multitag all make their per-tag poses T_CA here, so the estimator is tested
on exactly the poses the live detector publishes.

Pipeline for N tags at once (:func:`tag_poses`):

1. corners (OpenCV-convention pixels, the C library's det->p order) -> ideal normalized
   coordinates and undistorted pixels in the same K (:func:`undistort_corners`);
2. both solutions of the planar ambiguity by IPPE [1] (the square special case OpenCV calls
   SOLVEPNP_IPPE_SQUARE);
3. a few Gauss-Newton steps on the pixel reprojection error: IPPE's rotation comes from the
   homography's Jacobian at the tag centre, close to, not at, the reprojection-error
   minimum (near a frontal view its tilt can be several degrees short);
4. best first by RMS reprojection error, ``ambiguity_ratio = err_best / err_alt`` (near 0:
   clear; near 1: ambiguous), with an optional floor.

Steps 2-4 are one compiled loop over the tags, :func:`tagvio.tagpose_kernel.ippe_poses`
(Cython; its docstring has the algebra and why it is compiled).

Object points are :func:`tagvio.tagmap.tag_corners_local` (det->p order: (-s/2, s/2),
(s/2, s/2), (s/2, -s/2), (-s/2, -s/2) in the tag frame x right, y down, z into the tag),
exactly the order SOLVEPNP_IPPE_SQUARE requires; the tests compare with
``cv2.solvePnPGeneric``.

[1] T. Collins, A. Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.tagpose_kernel import ippe_poses

__all__ = [
    "TagPoses",
    "corner_poses",
    "tag_poses",
    "undistort_corners",
]

F64 = NDArray[np.float64]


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
    q, t, err, ok = ippe_poses(
        np.ascontiguousarray(xn if every else xn[idx], dtype=np.float64),
        np.ascontiguousarray(undist if every else undist[idx], dtype=np.float64),
        np.ascontiguousarray(sizes[idx] / 2.0, dtype=np.float64),
        np.ascontiguousarray(K, dtype=np.float64),
        refine_iters,
    )
    floor = ambiguity_floor_px
    failed = 0
    # one pass over plain lists (zip, no per-tag numpy indexing)
    for i, ok_j, (tb, ta), (qb, qa), (eb, ea) in zip(
        idx.tolist(), ok.tolist(), t.tolist(), q.tolist(), err.tolist(), strict=True
    ):
        if not ok_j:
            failed += 1
            continue
        fa = max(ea, floor)
        out[i] = (
            [{"p": tb, "q": qb, "reproj_err_px": eb}, {"p": ta, "q": qa, "reproj_err_px": ea}],
            max(eb, floor) / fa if fa > 0.0 else 1.0,
        )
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
