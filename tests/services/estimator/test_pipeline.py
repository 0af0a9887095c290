"""Rendered image -> the real detector core -> every estimator: poses against the truth.

Independent path: services/detector/synthetic renders the seed-737 map from a known pose
(anti-aliased tag bitmaps, light noise), services/detector/core.DetectorCore finds the tags
with the AprilTag C library and solves IPPE; the estimators get its Detections message as
the live service would.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.factory import make_estimator
from tagvio.camera_model import CameraModel
from tagvio.geometry import invert
from tagvio.tagmap import load_map
from tagvio.vehicle import load_vehicle
from tests.conftest import REPO
from tests.services.estimator.helpers import looking_down

detector_core = pytest.importorskip("services.detector.core")
synthetic = pytest.importorskip("services.detector.synthetic")


@pytest.fixture(scope="module")
def detected():
    """One 720x480 frame from 0.9 m over seed-737, detected by the detector core."""
    from services.detector.config import Config as DetectorConfig

    tag_map = load_map(REPO / "configs/maps/seed-737.yaml")
    K = np.array([[600.0, 0, 360.0], [0, 600.0, 240.0], [0, 0, 1]])
    cam = CameraModel(720, 480, K, np.zeros(5), name="down")
    T_WC = looking_down(1.3, 1.1, 0.9, yaw=0.4)
    placed = synthetic.map_view(tag_map, K, 720, 480, T_WC, margin_px=3)
    img = synthetic.render(K, 720, 480, placed, noise_sigma=2.0, seed=1)
    core = detector_core.DetectorCore(DetectorConfig(), tag_map, cam)
    det = core.detect(img, stamp_ns=10**18, seq=1, camera_name="down")
    core.close()
    return tag_map, cam, T_WC, det, len(placed)


def test_detector_to_multitag(detected):
    """multitag from real detections: within 2 mm and 0.1 deg of the rendered pose, all tags used."""
    tag_map, cam, T_WC, det, n_placed = detected
    assert len(det["tags"]) >= 0.8 * n_placed >= 8
    T_BC = load_vehicle("qr01").T_BC
    out = make_estimator("multitag", tag_map, T_BC, cam).update(det, None)
    T_WB = T_WC @ invert(T_BC)
    assert out["valid"] and out["n_used"] == len(det["tags"])
    assert np.linalg.norm(np.array(out["p"]) - T_WB[:3, 3]) < 0.002
    from tagvio.geometry import quat_angle, rot_to_quat

    assert np.degrees(quat_angle(out["q"], rot_to_quat(T_WB[:3, :3]))) < 0.1


@pytest.mark.parametrize("method", ["jbo", "two-size", "iqr", "mean", "iqr+fir"])
def test_detector_to_thesis_methods(detected, method):
    """The thesis methods from the same detections: a pose within 5 cm (single-tag accuracy)."""
    tag_map, cam, T_WC, det, _ = detected
    out = make_estimator(method, tag_map, None, cam).update(det, None)
    assert out["valid"]
    assert np.linalg.norm(np.array(out["p"]) - T_WC[:3, 3]) < 0.05
