"""The compiled tag-pose kernel against OpenCV: its IPPE, its own refinement, its reprojection.

Each test builds the expected numbers independently (cv2.solvePnPGeneric with
SOLVEPNP_IPPE_SQUARE, cv2.solvePnP's Levenberg-Marquardt, cv2.projectPoints); none reuses
tagvio's algebra.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tagvio.geometry import quat_to_rot
from tagvio.tagmap import tag_corners_local
from tagvio.tagpose_kernel import ippe_poses

K = np.array([[610.0, 0.0, 352.0], [0.0, 604.0, 247.0], [0.0, 0.0, 1.0]])


LM_TIGHT = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-15)


def _views(n: int, seed: int, noise_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """n tags of half-size 1 at random poses: (xn, undistorted px, true (R, t) list)."""
    rng = np.random.default_rng(seed)
    obj = tag_corners_local(2.0)
    px, poses = [], []
    for _ in range(n):
        rv = rng.normal(size=3) * 0.5
        tv = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(4, 20)])
        img, _ = cv2.projectPoints(obj, rv, tv, K, None)
        px.append(img.reshape(4, 2) + rng.normal(size=(4, 2)) * noise_px)
        poses.append((cv2.Rodrigues(rv)[0], tv))
    und = np.array(px)
    xn = np.empty_like(und)
    xn[..., 1] = (und[..., 1] - K[1, 2]) / K[1, 1]
    xn[..., 0] = (und[..., 0] - K[0, 2] - K[0, 1] * xn[..., 1]) / K[0, 0]
    return xn, und, obj, poses


def _rms(obj: np.ndarray, rv: np.ndarray, tv: np.ndarray, px: np.ndarray) -> float:
    proj, _ = cv2.projectPoints(obj, rv, tv, K, None)
    return float(np.sqrt(((proj.reshape(4, 2) - px) ** 2).sum(axis=1).mean()))


def _rt(q: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return quat_to_rot(q), t


def test_raw_solutions_are_opencvs_ippe_square() -> None:
    """iters = 0: both solutions equal cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)'s to 1e-9.

    The object points are tag_corners_local(2), our det->p order, handed to OpenCV as they are.
    """
    xn, und, obj, _ = _views(50, 1, 1.5)
    q, t, _err, ok = ippe_poses(xn, und, np.ones(len(xn)), K, 0)
    assert ok.all()
    for i in range(len(xn)):
        _, rvs, tvs, _ = cv2.solvePnPGeneric(obj, und[i], K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        cv_sols = [(cv2.Rodrigues(r)[0], tv.ravel()) for r, tv in zip(rvs, tvs, strict=True)]
        for k in range(2):
            R, tk = _rt(q[i, k], t[i, k])
            d = min(np.abs(R - Rc).max() + np.abs(tk - tc).max() for Rc, tc in cv_sols)
            assert d < 1e-9


def test_refined_poses_are_least_squares_minima_by_opencv() -> None:
    """After enough Gauss-Newton steps the best solution is the reprojection minimum.

    Corners 1.5 px noisy; 8 iterations. OpenCV's Levenberg-Marquardt (solvePnPRefineLM, tight
    criteria) started at our best solution does not move it (1e-7 rad, 1e-6 of the
    distance), and its error is not above OpenCV's refinement of its own IPPE solutions.
    Both reported errors are the RMS corner distance of cv2.projectPoints at their poses.
    (The alternative is not always a minimum: with noise on a small tag it can lie on the
    slope into the best one's basin, where OpenCV's LM slides it 0.5 rad.)
    """
    xn, und, obj, _ = _views(40, 2, 1.5)
    half = np.full(len(xn), 0.064)
    q, t, err, ok = ippe_poses(xn, und, half, K, 8)
    assert ok.all()
    for i in range(len(xn)):
        for k in range(2):
            R, tk = _rt(q[i, k], t[i, k] / half[i])
            r0 = cv2.Rodrigues(R)[0]
            assert err[i, k] == pytest.approx(_rms(obj, r0, tk, und[i]), rel=1e-9, abs=1e-12)
        R, tk = _rt(q[i, 0], t[i, 0] / half[i])
        rv, tv = cv2.solvePnPRefineLM(
            obj, und[i], K, None, cv2.Rodrigues(R)[0], tk.reshape(3, 1).copy(), criteria=LM_TIGHT
        )
        assert np.linalg.norm(cv2.Rodrigues(R @ cv2.Rodrigues(rv)[0].T)[0]) < 1e-7
        assert np.abs(tk - tv.ravel()).max() < 1e-6 * np.linalg.norm(tk)
        _, rvs, tvs, _ = cv2.solvePnPGeneric(obj, und[i], K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        cv_best = min(
            _rms(obj, *cv2.solvePnPRefineLM(obj, und[i], K, None, r, tv, criteria=LM_TIGHT), und[i])
            for r, tv in zip(rvs, tvs, strict=True)
        )
        assert err[i, 0] <= err[i, 1] and err[i, 0] <= cv_best + 1e-9


def test_one_step_moves_ippe_towards_the_minimum() -> None:
    """One Gauss-Newton step (the detector's default) lowers the best error below IPPE's.

    (View 0 of this seed has a solution behind the camera: not ok, before and after.)
    """
    xn, und, _obj, _ = _views(40, 3, 1.0)
    half = np.ones(len(xn))
    _, _, e0, ok0 = ippe_poses(xn, und, half, K, 0)
    _, _, e1, ok = ippe_poses(xn, und, half, K, 1)
    assert ok.tolist() == ok0.tolist() and ok.sum() == 39
    assert (e1[ok, 0] <= e0[ok, 0] + 1e-12).all() and (e1[ok, 0] < e0[ok, 0]).mean() > 0.9


def test_quaternions_are_unit_wxyz_with_w_nonnegative() -> None:
    xn, und, _obj, truth = _views(30, 4, 0.0)
    q, t, _err, ok = ippe_poses(xn, und, np.ones(len(xn)), K, 2)
    assert ok.all()
    assert np.allclose(np.linalg.norm(q, axis=2), 1.0, atol=1e-12)
    assert (q[..., 0] >= 0.0).all()
    for i, (R0, t0) in enumerate(truth):  # noiseless corners: the best pose is the truth
        assert np.abs(quat_to_rot(q[i, 0]) - R0).max() < 1e-9
        assert np.abs(t[i, 0] - t0).max() < 1e-8


def test_bad_quads_fail_alone() -> None:
    """A collapsed quad and NaN corners are not ok; their neighbours are."""
    xn, und, _obj, _ = _views(5, 5, 0.5)
    xn[1] = xn[1, 0]  # four corners on one point
    und[1] = und[1, 0]
    xn[2, 3] = np.nan
    und[2, 3] = np.nan
    q, t, err, ok = ippe_poses(xn, und, np.ones(5), K, 1)
    assert ok.tolist() == [True, False, False, True, True]
    good = [0, 3, 4]
    assert np.isfinite(q[good]).all() and np.isfinite(err[good]).all() and (t[good, :, 2] > 0.0).all()


def test_shapes_are_checked() -> None:
    xn, und, _obj, _ = _views(3, 6, 0.5)
    with pytest.raises(ValueError, match="N, 4, 2"):
        ippe_poses(xn, und[:2], np.ones(3), K, 1)
    with pytest.raises(ValueError, match="N, 4, 2"):
        ippe_poses(xn, und, np.ones(2), K, 1)
    out = ippe_poses(xn[:0], und[:0], np.ones(0), K, 1)
    assert [a.shape for a in out] == [(0, 2, 4), (0, 2, 3), (0, 2), (0,)]
