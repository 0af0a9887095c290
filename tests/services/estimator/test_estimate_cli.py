"""``tagvio estimate`` on unrelated views: the no-pose summary and ``--independent``.

300 views of the seed map from random poses, 50 ms apart (a benchmark set: each view is
unrelated to the one before), written as a CSV of raw corners with 0.3 px noise.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from services.estimator.cli import main, read_poses
from services.estimator.synth import crb_body_position, random_camera_pose, visible_corners
from tagvio.camera_model import load_camera
from tagvio.tagmap import load_map
from tests.conftest import REPO

MAP = REPO / "configs/maps/seed-737.yaml"
CAM = REPO / "configs/cameras/default.yaml"
SIGMA = 0.3


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """(corners.csv, {stamp: (T_WC, ids)}) of 300 unrelated views 50 ms apart."""
    rng = np.random.default_rng(11)
    tag_map, cam = load_map(MAP), load_camera(CAM)
    path = tmp_path_factory.mktemp("views") / "corners.csv"
    truth = {}
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stamp_ns", "tag_id", "c0x", "c0y", "c1x", "c1y", "c2x", "c2y", "c3x", "c3y"])
        for k in range(300):
            stamp = 10**18 + k * 50_000_000
            T_WC = random_camera_pose(rng, tag_map, (0.6, 1.6), 25.0)
            vis = visible_corners(tag_map, cam, T_WC)
            assert len(vis) >= 3
            for tid in sorted(vis):
                px = vis[tid] + rng.normal(0.0, SIGMA, size=(4, 2))
                w.writerow([stamp, tid, *px.reshape(-1).tolist()])
            truth[stamp] = (T_WC, sorted(vis))
    return path, truth


def _estimate(views, tmp_path, *extra):
    out = tmp_path / "poses.csv"
    argv = ["--map", str(MAP), "--camera", str(CAM), "--detections", str(views[0]), "--out", str(out)]
    assert main([*argv, "--estimator", "multitag", "--set", f"sigma_px={SIGMA}", *extra]) == 0
    return read_poses(out)


def test_frames_without_a_pose_are_counted_by_reason(views, tmp_path, capsys):
    """Without --independent the jump gate holds most unrelated views: the run says so.

    Result: far fewer than 300 poses, and a last line counting the held frames with the hint.
    """
    poses = _estimate(views, tmp_path)
    out = capsys.readouterr().out
    assert len(poses) < 150
    line = out.strip().splitlines()[-1]
    assert line.startswith(f"frames without a pose: {300 - len(poses)} (jump held ")
    assert "--independent" in line


def test_independent_views_all_get_a_pose_at_the_cramer_rao_bound(views, tmp_path, capsys):
    """--independent: 300 poses, position RMSE within 1.3 x the CRB of the corners, no summary line."""
    poses = _estimate(views, tmp_path, "--independent")
    assert "without a pose" not in capsys.readouterr().out
    assert len(poses) == 300
    tag_map, cam = load_map(MAP), load_camera(CAM)
    sq, bound = [], []
    for stamp, (T_WC, ids) in views[1].items():
        e = poses[stamp][:3] - T_WC[:3, 3]
        sq.append(e @ e)
        bound.append(np.trace(crb_body_position(tag_map, cam, T_WC, np.eye(4), ids, SIGMA)))
    ratio = float(np.sqrt(np.mean(sq) / np.mean(bound)))
    assert ratio <= 1.3, ratio
