"""The detector on real photos: the AprilTag C library's regression images, strand-braid, dt-apriltags.

Data credits (tests/data/<dataset>/PROVENANCE.md): apriltag-c = AprilRobotics/apriltag test/data
(code BSD-2, photos CC BY-SA 2.0 NASA Kennedy); strand-braid = strawlab/strand-braid (frame1 BSD-2);
dt-apriltags = duckietown/lib-dt-apriltags test/test_files (BSD-2).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from services.detector.config import Config
from services.detector.core import PIXEL_OFFSET, DetectorCore
from tagvio.camera_model import CameraModel
from tagvio.geometry import quat_to_rot

DATA = Path(__file__).resolve().parents[2] / "data"
APRILTAG_C = sorted((DATA / "apriltag-c").glob("*.jpg"))


def _expected(txt: Path) -> list[tuple[int, np.ndarray]]:
    out = []
    for line in txt.read_text().splitlines():
        nums = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
        out.append((int(nums[0]), np.array(nums[1:9]).reshape(4, 2)))
    return out


def test_apriltag_c_golden_corners() -> None:
    """The C library's own regression output, reproduced through our core.

    1. Detect tag36h11 with the upstream test settings (quad_decimate 1, refine_edges off).
    2. Match every expected tag to a detection whose 4 corners, in the same det->p order,
       are within 0.5 px.
    The .txt files are the C library's coordinates, whose pixel centres are at +0.5; our
    corners are OpenCV-convention (centre of the top-left pixel = (0, 0)), so 0.5 is added
    back before comparing. Upstream decodes its JPEGs with its own decoder; with OpenCV's,
    46 of 47 is the stated expectation (one miss allowed).
    Result: >= 46 of 47 tags matched, each corner within 0.5 px, in order.
    """
    assert len(APRILTAG_C) == 3
    core = DetectorCore(Config(family="tag36h11", quad_decimate=1.0, refine_edges=False))
    total = matched = 0
    worst = 0.0
    for jpg in APRILTAG_C:
        img = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
        msg = core.detect(img, stamp_ns=1)
        got = [np.asarray(t["corners_px"]) + PIXEL_OFFSET for t in msg["tags"]]
        for tid, exp in _expected(jpg.with_suffix(".txt")):
            total += 1
            errs = [np.abs(g - exp).max() for g in got]
            if errs and min(errs) <= 0.5:
                matched += 1
                worst = max(worst, min(errs))
                k = int(np.argmin(errs))
                assert msg["tags"][k]["id"] == tid
    print(f"apriltag-c: {matched}/{total} matched, worst corner {worst:.3f} px")
    assert total == 47
    assert matched >= 46


def test_strand_braid_frame1() -> None:
    """strand-braid frame1: one tagStandard41h12, id 123, centre (272.6, 110.9) +- 0.5 px (library
    convention, so +0.5 to ours); the 36h11 detector finds nothing in the same photo.
    """
    img = cv2.imread(str(DATA / "strand-braid" / "frame1-tagStandard41h12.jpg"), cv2.IMREAD_GRAYSCALE)
    core = DetectorCore(Config(quad_decimate=2.0, quad_sigma=0.0, refine_edges=True, decode_sharpening=0.25))
    msg = core.detect(img, stamp_ns=5, seq=1)
    assert [t["id"] for t in msg["tags"]] == [123]
    tag = msg["tags"][0]
    assert tag["family"] == "tagStandard41h12"
    c = np.asarray(tag["center_px"]) + PIXEL_OFFSET
    assert np.linalg.norm(c - [272.6, 110.9]) <= 0.5
    other = DetectorCore(Config(family="tag36h11")).detect(img, stamp_ns=5)
    assert other["tags"] == []


ROT_INFO = yaml.safe_load((DATA / "dt-apriltags" / "test_info.yaml").read_text())


@pytest.mark.parametrize("name", ROT_INFO["rotation_test"]["files"])
def test_dt_apriltags_rotation(name: str) -> None:
    """dt-apriltags rotation set: tag 76 turned about the vertical axis by the angle in the name.

    1. Detect with K and the tag size of test_info.yaml, no distortion (rectified images).
    2. Take the best pose R_CA; its rotation about the camera y axis is atan2(R[0,2], R[2,2])
       (the tag normal's direction in the camera x-z plane).
    Result: that angle is minus the file's angle within 6 deg (translation not checked: the
    yaml's 0.30 m does not match the images).
    """
    info = ROT_INFO["rotation_test"]
    cam = CameraModel(info["width"], info["height"], np.array(info["K"]), np.zeros(5), name="dt")
    core = DetectorCore(Config(family="tag36h11", tag_size=info["tag_size"]), None, cam)
    angle = int(re.search(r"_(-?\d+)\.png$", name).group(1))
    img = cv2.imread(str(DATA / "dt-apriltags" / name), cv2.IMREAD_GRAYSCALE)
    msg = core.detect(img, stamp_ns=1)
    assert [t["id"] for t in msg["tags"]] == [76]
    tag = msg["tags"][0]
    best, alt = tag["poses"]
    assert best["reproj_err_px"] <= alt["reproj_err_px"]
    assert tag["ambiguity_ratio"] == pytest.approx(best["reproj_err_px"] / alt["reproj_err_px"])
    R = quat_to_rot(best["q"])
    ry = np.degrees(np.arctan2(R[0, 2], R[2, 2]))
    assert abs(ry - (-angle)) <= 6.0, f"{name}: rotation about y {ry:.1f} deg, expected {-angle}"
    assert 0.15 < best["p"][2] < 0.30


def test_dt_apriltags_sample_ids() -> None:
    """dt-apriltags test_image.png holds ids 60, 82, 318, 328, 387 (upstream's expectation).

    Small tags: full resolution (quad_decimate 1) as upstream's test; at decimate 2 only 2 are found.
    """
    info = ROT_INFO["sample_test"]
    cam = CameraModel(info["width"], info["height"], np.array(info["K"]), np.zeros(5))
    cfg = Config(family="tag36h11", tag_size=info["tag_size"], quad_decimate=1.0)
    core = DetectorCore(cfg, None, cam)
    img = cv2.imread(str(DATA / "dt-apriltags" / info["file"]), cv2.IMREAD_GRAYSCALE)
    msg = core.detect(img, stamp_ns=1)
    assert [t["id"] for t in msg["tags"]] == [60, 82, 318, 328, 387]
    assert all(len(t["poses"]) == 2 for t in msg["tags"])
