"""The one camera_info YAML writer: ROS layout, and what it writes reads back to the same camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from tagvio.camera_model import CameraModel, camera_info_doc, load_camera, save_camera

REPO = Path(__file__).resolve().parents[2]


def test_written_file_equals_a_ros_camera_calibration_file(tmp_path: Path) -> None:
    """configs/cameras/qr01-picam.yaml is laid out as ROS camera_calibration writes (all eight keys,
    in its order). Loaded and written again: the same mapping, key for key and in the same order."""
    ros = REPO / "configs" / "cameras" / "qr01-picam.yaml"
    out = save_camera(load_camera(ros), tmp_path / "cam.yaml", "copy of qr01-picam")
    assert out.read_text().startswith("# copy of qr01-picam\n")
    want, got = yaml.safe_load(ros.read_text()), yaml.safe_load(out.read_text())
    assert list(got) == list(want)
    assert got == want


@pytest.mark.parametrize(
    ("model", "dist"),
    [("plumb_bob", [0.1, -0.2, 0.001, -0.002, 0.05]), ("equidistant", [0.01, -0.02, 0.003, -0.001])],
)
def test_round_trip_both_models(tmp_path: Path, model: str, dist: list[float]) -> None:
    cam = CameraModel.simple(640, 400, 512.5, 510.25, 321.0, 198.5, dist, model=model, name="down")  # type: ignore[arg-type]
    back = load_camera(save_camera(cam, tmp_path / "c.yaml"))
    assert (back.width, back.height, back.model, back.name) == (640, 400, model, "down")
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.D, cam.D)
    doc = camera_info_doc(cam)
    P = np.array(doc["projection_matrix"]["data"]).reshape(3, 4)
    assert np.array_equal(P[:, :3], cam.K) and np.array_equal(P[:, 3], np.zeros(3))
    assert doc["distortion_coefficients"]["cols"] == len(dist)


@pytest.mark.parametrize(
    "dist",
    [
        [0.15, -0.3, 0.0, 0.0, 0.0],
        [0.1, -0.2, 0.001, -0.002, 0.05],
        [-0.4, 0.3, -0.01, 0.02, -0.1],
        [0.0] * 5,
    ],
)
def test_plumb_bob_distortion_is_opencvs_bit_for_bit(dist: list[float]) -> None:
    """distort_normalized (numpy) against cv2.projectPoints of the rays (x, y, 1): the same doubles.

    50,000 points of the field and beyond (|x|, |y| up to ~3), signed zeros, points whose
    distortion overflows (OpenCV: NaN in both coordinates), inf and NaN input. Measured: equal in
    every bit of every point, NaN where OpenCV gives NaN.
    """
    cam = CameraModel.simple(640, 400, 512.5, 510.25, 321.0, 198.5, dist, name="down")
    rng = np.random.default_rng(7)
    xy = np.concatenate(
        [
            rng.normal(size=(50_000, 2)) * 0.6,
            rng.normal(size=(500, 2)) * 10 ** rng.uniform(-300, 300, size=(500, 2)),
            [
                [0.0, 0.0],
                [-0.0, 0.0],
                [0.0, -0.0],
                [np.inf, 0.0],
                [np.nan, 1.0],
                [1e60, 1.0],
                [-np.inf, -np.inf],
            ],
        ]
    )
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(-1, 1, 3)
    want = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, cam.D)[0].reshape(-1, 2)
    got = cam.distort_normalized(xy)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert int(np.isnan(want).any(axis=1).sum()) > 10  # the overflow cases are exercised
    fin = ~np.isnan(want)
    assert np.array_equal(got[fin].view(np.int64), want[fin].view(np.int64))
