"""Tags that arrive without poses (no calibration, or unknown size) are handled without warnings.

Regression: the thesis path divided inf by inf for such tags before discarding the result
(a RuntimeWarning, an error under filterwarnings=error). Found by bench_scale on a 10k map.
"""

from __future__ import annotations

import copy

import pytest
from samples import sample_messages

from services.estimator.factory import make_estimator
from tagvio import wire
from tagvio.camera_model import CameraModel
from tagvio.tagmap import load_map

MAP = load_map("configs/maps/seed-737.yaml")
CAM = CameraModel.simple(720, 480, 600.0)


@pytest.mark.parametrize("spec", ["jbo", "two-size", "iqr", "euc", "iqr+fir", "multitag"])
def test_a_tag_without_poses_is_no_warning_and_a_valid_message(spec: str) -> None:
    det = sample_messages()["tagvio.Detections/1"]
    bare = copy.deepcopy(det["tags"][0])
    bare.update(id=6)
    bare.pop("poses")
    bare.pop("ambiguity_ratio")
    det["tags"] = [det["tags"][0], bare]
    est = make_estimator(spec, MAP, None, CAM)
    out = est.update(det, None)
    wire.validate(out, expect="tagvio.VisionPose/1")
    assert out["n_tags"] >= 1
