"""plumb_bob undistortion (tagvio.camera_kernel) against OpenCV and against the forward model.

- The same doubles as cv2.undistortPoints with CameraModel's criteria (40 iterations or
  1e-10 px), on random lenses (radial and tangential, strong and mild), skewed K, pixels
  inside and outside the image, wherever the lens has an inverse (inside its fold); and on
  every shipped camera at every pixel.
- Far past a strong lens's fold, OpenCV's loop stops where the radial factor turns
  negative and returns the pinhole start; so does the kernel.
- Distorting its result again (CameraModel.distort_normalized, cv2.projectPoints' model)
  lands on the pixel.
- CameraModel.normalize goes through it for plumb_bob with distortion.
- Malformed input raises.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tagvio.camera_kernel import EPS_PX, MAX_ITER, undistort_plumb_bob
from tagvio.camera_model import CameraModel


def _cv2(px: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, MAX_ITER, EPS_PX)
    return cv2.undistortPoints(px.reshape(-1, 1, 2), K, D, criteria=crit).reshape(-1, 2)


def _fold_radius(D: np.ndarray) -> float:
    """The normalized radius where r (1 + k1 r^2 + k2 r^4 + k3 r^6) stops growing (inf if never)."""
    r = np.linspace(0.0, 3.0, 30001)
    g = r * (1 + D[0] * r**2 + D[1] * r**4 + D[4] * r**6)
    down = np.flatnonzero(np.diff(g) <= 0)
    return float(r[down[0]]) if len(down) else np.inf


@pytest.mark.parametrize("seed", range(12))
def test_the_same_doubles_as_cv2_undistort_points(seed: int) -> None:
    """Random lens and K (skewed in two cases); 50000 pixels from 60 px outside to 60 px past
    the image. Wherever OpenCV's answer is an inverse (distorted again, it lands within
    1e-6 px of the pixel) well inside the lens's fold (0.9 of the radius where the radial
    map stops growing), every coordinate equals OpenCV's bit for bit; most lenses have no
    fold near the image and are compared at every pixel."""
    rng = np.random.default_rng(seed)
    D = rng.normal(0.0, [0.25, 0.25, 0.01, 0.01, 0.15])
    skew = 0.4 if seed % 6 == 5 else 0.0
    K = np.array([[590.0 + 7 * seed, skew, 358.3], [0.0, 601.5, 241.9], [0.0, 0.0, 1.0]])
    cam = CameraModel(720, 480, K, D)
    px = np.c_[rng.uniform(-60, 780, 50000), rng.uniform(-60, 540, 50000)]
    mine = undistort_plumb_bob(px, K[0, 0], K[1, 1], K[0, 2], K[1, 2], D)
    theirs = _cv2(px, K, D)
    inverse = np.max(np.abs(_distorted(cam, theirs) - px), axis=1) < 1e-6
    inside = np.hypot(theirs[:, 0], theirs[:, 1]) < 0.9 * _fold_radius(D)
    keep = inverse & inside
    assert keep.mean() > 0.5
    np.testing.assert_array_equal(mine[keep], theirs[keep])


@pytest.mark.parametrize("name", ["default", "hr01-d435", "qr01-picam"])
def test_every_shipped_camera_matches_cv2_everywhere(name: str) -> None:
    """configs/cameras/NAME.yaml: every pixel of the image and a 20 px margin, as
    CameraModel.normalize returns them, equals cv2.undistortPoints."""
    from pathlib import Path

    from tagvio.camera_model import load_camera

    cam = load_camera(Path(__file__).parents[2] / "configs" / "cameras" / f"{name}.yaml")
    u, v = np.meshgrid(np.arange(-20, cam.width + 20, 3.7), np.arange(-20, cam.height + 20, 3.1))
    px = np.c_[u.ravel(), v.ravel()]
    theirs = _cv2(px, cam.K, cam.D) if cam.has_distortion else (px - cam.K[:2, 2]) / [cam.fx, cam.fy]
    np.testing.assert_array_equal(cam.normalize(px), theirs)


def _distorted(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """Pixels of normalized coordinates through the forward model (cv2.projectPoints' doubles)."""
    return cam.distort_normalized(xn)


def test_far_outside_the_lens_field_returns_the_pinhole_start() -> None:
    """A strong negative k2: far pixels make the radial factor negative; OpenCV's loop
    (undistort.dispatch.cpp, ``regression_14583``) stops there and returns the pinhole
    normalisation, and so does the kernel. Some of these pixels must take that branch; those
    inside the fold are exact inverses."""
    cam = CameraModel(
        640,
        480,
        np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]),
        np.array([0.1, -2.0, 0.0, 0.0, 0.0]),
    )
    px = np.c_[np.linspace(-3000, 3600, 4001), np.linspace(-2000, 2500, 4001)]
    mine = undistort_plumb_bob(px, 500.0, 500.0, 320.0, 240.0, cam.D)
    pinhole = (px - [320.0, 240.0]) * (1.0 / 500.0)
    start = np.all(mine == pinhole, axis=1)
    assert 100 < start.sum() < len(px) - 100
    rf = _fold_radius(cam.D)
    widest = rf * (1 + 0.1 * rf**2 - 2.0 * rf**4)  # the largest distorted radius the lens makes
    inside = np.hypot(pinhole[:, 0], pinhole[:, 1]) < 0.9 * widest
    assert inside.sum() > 100 and not start[inside].any()
    assert np.max(np.abs(_distorted(cam, mine[inside]) - px[inside])) < 1e-9


def test_distorting_the_result_lands_on_the_pixel() -> None:
    cam = CameraModel(
        720,
        480,
        np.array([[600.0, 0, 361.0], [0, 598.0, 239.0], [0, 0, 1]]),
        np.array([0.15, -0.3, 0.001, -0.002, 0.05]),
    )
    rng = np.random.default_rng(3)
    px = np.c_[rng.uniform(0, 720, 2000), rng.uniform(0, 480, 2000)]
    xn = undistort_plumb_bob(px, cam.fx, cam.fy, cam.cx, cam.cy, cam.D)
    assert np.max(np.abs(_distorted(cam, xn) - px)) < 1e-9


def test_camera_model_normalize_uses_it_for_plumb_bob_only() -> None:
    K = np.array([[600.0, 0, 360.0], [0, 600.0, 240.0], [0, 0, 1]])
    px = np.array([[10.0, 20.0], [700.5, 470.25], [360.0, 240.0]])
    lens = CameraModel(720, 480, K, np.array([0.15, -0.3, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(lens.normalize(px), _cv2(px, K, lens.D))
    np.testing.assert_array_equal(
        lens.normalize(px[:, ::-1].T.T[:, ::-1]), lens.normalize(px)
    )  # strided input
    pinhole = CameraModel(720, 480, K, np.zeros(5))
    np.testing.assert_array_equal(pinhole.normalize(px), (px - [360.0, 240.0]) / 600.0)


def test_malformed_input_raises() -> None:
    with pytest.raises(ValueError, match="5 coefficients"):
        undistort_plumb_bob(np.zeros((3, 2)), 600.0, 600.0, 0.0, 0.0, np.zeros(4))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        undistort_plumb_bob(np.zeros((3, 3)), 600.0, 600.0, 0.0, 0.0, np.zeros(5))
    assert undistort_plumb_bob(np.zeros((0, 2)), 600.0, 600.0, 0.0, 0.0, np.zeros(5)).shape == (0, 2)
