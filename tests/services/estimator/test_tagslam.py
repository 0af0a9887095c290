"""Real recordings: TagSLAM tests 1 (fisheye), 16 and 17 re-estimated through ``tagvio estimate``.

Data: tests/data/tagslam (berndpfrommer/tagslam_test, Apache-2.0; see PROVENANCE.md). The
reference is TagSLAM's own optimised camera trajectory; the map is TagSLAM's optimised tag
poses. Steps: import the test folder (map, camera, corner CSV, reference), run the CLI's
estimate path with multitag, compare by stamp. Result: p95 position error within 1 mm
(16, 17) and 12 mm (1), a pose in every referenced frame but test 1's first (one tag alone
at start-up: the start-up consensus waits for a second frame that agrees; jumpgate.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator import tagslam
from services.estimator.cli import compare, main
from tagvio.geometry import apply, invert
from tests.conftest import DATA

TS = DATA / "tagslam"


@pytest.mark.parametrize(
    ("test", "p95_mm", "lost"), [("test_16", 1.0, 0), ("test_17", 1.0, 0), ("test_1", 12.0, 1)]
)
def test_multitag_matches_the_reference(tmp_path, test, p95_mm, lost):
    """multitag p95 position error against TagSLAM's trajectory within the acceptance bound."""
    out = tmp_path / "imp"
    assert main(["import-tagslam", str(TS / test), str(out)]) == 0
    poses = tmp_path / "poses.csv"
    rc = main(
        [
            "--map",
            str(out / "map.yaml"),
            "--camera",
            str(out / "camera.yaml"),
            "--detections",
            str(out / "detections.csv"),
            "--estimator",
            "multitag",
            "--out",
            str(poses),
        ]
    )
    assert rc == 0
    res = compare(poses, out / "reference.csv")
    n_ref = len((out / "reference.csv").read_text().splitlines()) - 1
    assert res["availability"] == pytest.approx(1.0 - lost / n_ref), res
    assert res["pos_mm"]["p95"] <= p95_mm, res


def test_map_conventions_reproduce_the_detections():
    """Projecting the imported map with the reference camera poses reproduces the corners.

    Independent check of the tag-frame conversion T_WA = T_WS · diag(1, -1, -1) and of the
    corner order: mean error about 0.1 px (16) as the data README states.
    """
    folder = TS / "test_16"
    m = tagslam.load_map(folder)
    cam = tagslam.load_camera(folder)
    ref = tagslam.load_reference(folder)
    errs = []
    for stamp, tags in tagslam.load_detections(folder):
        T_CW = invert(ref[stamp])
        for tid, c in tags:
            px = cam.project(apply(T_CW, m.tags[tid].corners_world()))
            errs.append(np.linalg.norm(px - c, axis=1).mean())
    assert np.mean(errs) < 0.15


def test_csv_frames_without_pose_keep_their_row(tmp_path):
    """A frame whose only tag is not in the map keeps a row with empty pose fields."""
    out = tmp_path / "imp"
    main(["import-tagslam", str(TS / "test_17"), str(out)])
    lines = (out / "detections.csv").read_text().splitlines()
    stamp0 = lines[1].split(",")[0]
    extra = f"{int(stamp0) - 1000},999,1,1,2,1,2,2,1,2"
    (out / "d2.csv").write_text("\n".join([lines[0], extra, *lines[1:40]]) + "\n")
    poses = tmp_path / "p.csv"
    assert (
        main(
            [
                "--map",
                str(out / "map.yaml"),
                "--camera",
                str(out / "camera.yaml"),
                "--detections",
                str(out / "d2.csv"),
                "--estimator",
                "iqr+fir",
                "--out",
                str(poses),
            ]
        )
        == 0
    )
    rows = poses.read_text().splitlines()
    assert rows[0] == "stamp_ns,x,y,z,qw,qx,qy,qz,var_x,var_y,var_z,var_rx,var_ry,var_rz,n_used,quality"
    first = rows[1].split(",")
    assert first[0] == str(int(stamp0) - 1000) and first[1:14] == [""] * 13
    assert all(r.split(",")[1] != "" for r in rows[2:])


def test_bad_inputs_exit_nonzero(tmp_path, capsys):
    """A CSV with the wrong header and a missing map give exit 1 and a message."""
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b,c\n1,2,3\n")
    out = tmp_path / "imp"
    main(["import-tagslam", str(TS / "test_17"), str(out)])
    rc = main(
        [
            "--map",
            str(out / "map.yaml"),
            "--camera",
            str(out / "camera.yaml"),
            "--detections",
            str(bad),
            "--out",
            str(tmp_path / "p.csv"),
        ]
    )
    assert rc == 1 and "expected the header" in capsys.readouterr().err
    rc = main(
        ["--map", str(tmp_path / "nope.yaml"), "--detections", str(bad), "--out", str(tmp_path / "p.csv")]
    )
    assert rc == 1


def test_mcap_recording_is_re_estimated(tmp_path):
    """An MCAP written by the recorder's writer (Detections + CameraInfo channels) runs through
    ``tagvio estimate`` without --camera and gives the same poses as the CSV path."""
    from services.estimator.detections import make_assembler
    from services.recorder.mcapio import McapRecorder
    from tagvio import keys, wire
    from tagvio.clock import SimClock

    out = tmp_path / "imp"
    main(["import-tagslam", str(TS / "test_17"), str(out)])
    m = tagslam.load_map(TS / "test_17")
    cam = tagslam.load_camera(TS / "test_17")
    frames = tagslam.load_detections(TS / "test_17")[:30]
    assemble = make_assembler(m, cam)
    rec_path = tmp_path / "rec.mcap"
    clock = SimClock(frames[0][0])
    info = wire.header("tagvio.CameraInfo/1", stamp_ns=frames[0][0], seq=1, source="cam")
    info.update(cam.to_message_fields())
    with McapRecorder(rec_path, clock=clock) as rec:
        rec.write(keys.camera_info("uav0", "cam0"), wire.encode(info), log_time_ns=frames[0][0])
        for i, (stamp, tags) in enumerate(frames):
            det = assemble(stamp, tags, i)
            rec.write(keys.detections("uav0"), wire.encode(det), log_time_ns=stamp + 1)
    poses_mcap = tmp_path / "pm.csv"
    assert (
        main(["--map", str(out / "map.yaml"), "--detections", str(rec_path), "--out", str(poses_mcap)]) == 0
    )
    res = compare(poses_mcap, out / "reference.csv")
    assert res["matched"] == 30 and res["pos_mm"]["p95"] < 1.0
