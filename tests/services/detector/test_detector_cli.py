"""``tagvio detect``: JSON on real photos, and one clear error line on bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.detector.cli import main

REPO = Path(__file__).resolve().parents[3]
DATA = REPO / "tests" / "data"


def test_detect_json_apriltag_c(capsys: pytest.CaptureFixture[str]) -> None:
    """Corners printed OpenCV-convention in det->p order: + 0.5 gives the C library's golden file.

    Data: AprilRobotics/apriltag test/data (BSD-2, photos CC BY-SA 2.0 NASA Kennedy).
    """
    jpg = DATA / "apriltag-c" / "34139872896_defdb2f8d9_c.jpg"
    rc = main(
        [
            str(jpg),
            "--family",
            "tag36h11",
            "--set",
            "quad_decimate=1",
            "--set",
            "refine_edges=false",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["image"] for r in out] == [str(jpg)]
    dets = out[0]["detections"]
    assert out[0]["width"] == 799 and out[0]["height"] == 533
    expected = []
    for line in jpg.with_suffix(".txt").read_text().splitlines():
        nums = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
        expected.append(np.array(nums[1:9]).reshape(4, 2))
    assert len(dets) == len(expected) == 10
    for exp in expected:
        errs = [np.abs(np.asarray(d["corners"]) + 0.5 - exp).max() for d in dets]
        assert min(errs) <= 0.5
    d = dets[0]
    assert set(d) >= {"id", "family", "hamming", "decision_margin", "center", "corners"}
    assert d["family"] == "tag36h11" and "pose" not in d  # no camera, no size: no pose


def test_detect_with_camera_and_size_prints_poses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """dt-apriltags rotation_-30 (BSD-2): with --camera (ROS YAML) and --tag-size a pose is printed,
    its rotation about the camera y axis near +30 deg.
    """
    info = yaml.safe_load((DATA / "dt-apriltags" / "test_info.yaml").read_text())["rotation_test"]
    cam = tmp_path / "cam.yaml"
    cam.write_text(
        yaml.safe_dump(
            {
                "image_width": info["width"],
                "image_height": info["height"],
                "camera_name": "dt",
                "camera_matrix": {"rows": 3, "cols": 3, "data": info["K"]},
                "distortion_model": "plumb_bob",
                "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0, 0, 0, 0, 0]},
            }
        )
    )
    img = DATA / "dt-apriltags" / "test_image_rotation_-30.png"
    rc = main([str(img), "--family", "tag36h11", "--camera", str(cam), "--tag-size", "0.065", "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)[0]["detections"][0]
    assert d["id"] == 76 and d["size_m"] == 0.065
    w, x, y, z = d["pose"]["q"]
    R02, R22 = 2 * (x * z + w * y), 1 - 2 * (x * x + y * y)
    assert abs(np.degrees(np.arctan2(R02, R22)) - 30.0) < 6.0
    assert d["pose"]["reproj_err_px"] <= d["pose_alt"]["reproj_err_px"]
    assert 0.0 < d["ambiguity_ratio"] <= 1.0


def test_detect_bad_input_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A missing file and a non-image each give one error line on stderr and exit 1."""
    assert main([str(tmp_path / "nope.png"), "--json"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.png" in err[0] and "no such file" in err[0]
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"this is not a picture")
    assert main([str(junk)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an image" in err[0]
    assert main([str(junk), "--set", "quad_decimate=0"]) == 1
    assert "quad_decimate" in capsys.readouterr().err


@pytest.mark.slow
def test_tagvio_detect_console_entry() -> None:
    """Through the tagvio command registry in a real process: strand-braid frame1 (BSD-2) -> id 123."""
    img = DATA / "strand-braid" / "frame1-tagStandard41h12.jpg"
    p = subprocess.run(
        [sys.executable, "-m", "apps.cli", "detect", str(img), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert [d["id"] for d in out[0]["detections"]] == [123]
    c = np.asarray(out[0]["detections"][0]["center"]) + 0.5
    assert np.linalg.norm(c - [272.6, 110.9]) <= 0.5
