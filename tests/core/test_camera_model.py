"""The one camera_info YAML writer: ROS layout, and what it writes reads back to the same camera."""

from __future__ import annotations

from pathlib import Path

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
