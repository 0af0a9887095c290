"""A tag that is not where the map says must not move the pose (issue 18, item 1).

Data: the TagSLAM recordings of tests/data/tagslam (test 17: 3 tags in every frame, test 16:
4-5, test 1: a fisheye, 1-4 tags, starting on one tag alone), imported as in test_tagslam.py.
Steps: run ``tagvio estimate`` with the true map, then with one tag moved in the map by 5, 10
and 25 m (or with the detections of one tag relabelled as another id: a second print of that
id elsewhere); compare the poses by stamp; run ``tagvio map check`` on the wrong case.

The independent reference is the ORACLE run: the same recording with the wrong tag's
detections deleted, on the true map (what a perfect rejection of that tag gives). Result:
every pose of the wrong case equals the oracle's (within 1 mm, no frame lost), so the wrong
tag moves nothing; and no pose is more than 5 cm from the unmodified run where the oracle
itself is within 5 cm (16, 17). Where the wrong tag carries the pose in the unmodified run
no estimator that leaves it out can stay within 5 cm; the bound is then the oracle's
(measured): test 1, tag 2 (the best-seen of 4 fisheye tags, alone in 3 of the first frames)
30.9 cm; test 1 with tag 1 printed as 2 13.9 cm; test 17 with the moved tag beside one good
tag (tag 4 dropped in every other block of 40 frames: a lone good tag's pose against the
two-tag one) 7.8 cm. Before the motion prior, the quarantine and the start-up consensus the
moved tag took the pose 25 m away (test 1: from its first frame on).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from apps.mapcli import main as map_main
from services.estimator.cli import main, read_poses
from tests.conftest import DATA

TS = DATA / "tagslam"


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """test_16 and test_17 imported (map.yaml, camera.yaml, detections.csv, base.csv: the true map's poses)."""
    root = tmp_path_factory.mktemp("tagslam")
    out = {}
    for test in ("test_1", "test_16", "test_17"):
        f = root / test
        assert main(["import-tagslam", str(TS / test), str(f)]) == 0
        _estimate(f, f / "map.yaml", f / "detections.csv", f / "base.csv")
        out[test] = f
    return out


def _estimate(folder: Path, tag_map: Path, detections: Path, out: Path) -> dict[int, np.ndarray]:
    argv = ["--map", str(tag_map), "--camera", str(folder / "camera.yaml"), "--detections", str(detections)]
    assert main([*argv, "--estimator", "multitag", "--out", str(out)]) == 0
    return read_poses(out)


def _moved_map(folder: Path, tag: int, offset_m: float, out: Path) -> Path:
    doc = yaml.safe_load((folder / "map.yaml").read_text())
    for t in doc["tags"]:
        if t["id"] == tag:
            t["position"][0] += offset_m
    out.write_text(yaml.safe_dump(doc))
    return out


def _rewrite(src: Path, out: Path, keep) -> Path:  # keep(frame index, row) -> row | None
    with src.open(newline="") as f, out.open("w", newline="") as g:
        rows = csv.reader(f)
        w = csv.writer(g)
        w.writerow(next(rows))
        frame, last = -1, None
        for row in rows:
            if row[0] != last:
                frame, last = frame + 1, row[0]
            new = keep(frame, row)
            if new is not None:
                w.writerow(new)
    return out


def _worst(base: dict[int, np.ndarray], other: dict[int, np.ndarray]) -> tuple[float, int]:
    """(largest position difference on common stamps, frames of base without a pose in other)."""
    common = sorted(set(base) & set(other))
    d = [float(np.linalg.norm(base[s][:3] - other[s][:3])) for s in common]
    return max(d), len(set(base) - set(other))


def _oracle(folder: Path, detections: Path, tag: int, out: Path) -> dict[int, np.ndarray]:
    """The true map's poses on ``detections`` without tag ``tag``'s rows (a perfect rejection of it)."""
    kept = _rewrite(
        detections, out.with_suffix(".det.csv"), lambda _k, row: None if int(row[1]) == tag else row
    )
    return _estimate(folder, folder / "map.yaml", kept, out)


def _no_influence(oracle, wrong, base, bound_m: float) -> None:
    """The wrong case equals the oracle (within 1 mm, no frame lost) and stays within bound_m of base."""
    worst, lost = _worst(oracle, wrong)
    assert worst <= 0.001 and lost == 0, ("vs the oracle", worst, lost)
    assert len(set(wrong) - set(oracle)) == 0, "a pose where the oracle has none"
    worst, _ = _worst(base, wrong)
    assert worst <= bound_m, ("vs the unmodified run", worst)


def _check(folder: Path, tag_map: Path, detections: Path, capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    rc = map_main(["check", str(detections), "--map", str(tag_map), "--camera", str(folder / "camera.yaml")])
    out = capsys.readouterr().out
    assert rc == 3, out
    return out


@pytest.mark.parametrize(
    ("test", "tag", "bound_m"), [("test_17", 0, 0.05), ("test_16", 2, 0.05), ("test_1", 2, 0.31)]
)
@pytest.mark.parametrize("offset_m", [5.0, 10.0, 25.0])
def test_a_moved_tag_does_not_move_the_pose_and_is_named(
    imported, tmp_path, capsys, test, tag, bound_m, offset_m
):
    """One tag moved in the map: every pose the oracle's, within bound_m of the true map's, the tag named."""
    folder = imported[test]
    det = folder / "detections.csv"
    base = read_poses(folder / "base.csv")
    wrong = _moved_map(folder, tag, offset_m, tmp_path / "moved.yaml")
    moved = _estimate(folder, wrong, det, tmp_path / "moved.csv")
    _no_influence(_oracle(folder, det, tag, tmp_path / "oracle.csv"), moved, base, bound_m)
    if bound_m <= 0.05:
        assert _worst(base, moved)[1] == 0  # (the oracle loses no frame here)
    out = _check(folder, wrong, det, capsys)
    seen = re.search(rf"tag {tag} moved: seen (\d+\.\d+) m from its map position", out)
    assert seen and abs(float(seen.group(1)) - offset_m) <= 0.02, out  # (test 1: 24.99 for 25)
    assert out.count(" moved: ") == 1 and "duplicate" not in out, out


@pytest.mark.parametrize(
    ("test", "fake", "as_id", "bound_m"),
    [("test_17", 0, 2, 0.05), ("test_16", 4, 0, 0.05), ("test_1", 1, 2, 0.14)],
)
def test_a_duplicated_id_does_not_move_the_pose_and_is_named(
    imported, tmp_path, capsys, test, fake, as_id, bound_m
):
    """Tag ``fake``'s detections carry id ``as_id`` (a second print of it): the oracle's poses, named duplicate."""
    folder = imported[test]
    base = read_poses(folder / "base.csv")
    det = _rewrite(
        folder / "detections.csv",
        tmp_path / "dup.csv",
        lambda _k, row: [row[0], str(as_id), *row[2:]] if int(row[1]) == fake else row,
    )
    dup = _estimate(folder, folder / "map.yaml", det, tmp_path / "dup_poses.csv")
    _no_influence(
        _oracle(folder, folder / "detections.csv", fake, tmp_path / "oracle.csv"), dup, base, bound_m
    )
    assert _worst(base, dup)[1] == 0
    out = _check(folder, folder / "map.yaml", det, capsys)
    assert f"tag {as_id} duplicate: fits its map position in" in out and "seen twice in one frame" in out, out


def test_a_moved_tag_beside_one_good_tag_does_not_teleport(imported, tmp_path):
    """test_17, tag 2 moved 25 m, tag 4 dropped in every other block of 40 frames (moved + one good tag).

    Result: every frame keeps its pose, each the oracle's (tag 2 deleted), within 7.8 cm of
    the true map's run on the same detections (the oracle's own difference: a lone good
    tag's pose against the two-tag one).
    """
    folder = imported["test_17"]
    det = _rewrite(
        folder / "detections.csv",
        tmp_path / "two.csv",
        lambda k, row: None if (k // 40) % 2 == 1 and int(row[1]) == 4 else row,
    )
    base = _estimate(folder, folder / "map.yaml", det, tmp_path / "base.csv")
    wrong = _moved_map(folder, 2, 25.0, tmp_path / "moved.yaml")
    moved = _estimate(folder, wrong, det, tmp_path / "moved.csv")
    _no_influence(_oracle(folder, det, 2, tmp_path / "oracle.csv"), moved, base, 0.078)
    assert _worst(base, moved)[1] == 0


def test_map_check_bad_input_exits_1_with_a_message(tmp_path, capsys):
    """A recording that does not exist, or a CSV without --camera: exit 1 and one line naming the problem."""
    m = DATA / "tagslam" / "missing.csv"
    seed = Path(__file__).resolve().parents[3] / "configs/maps/seed-737.yaml"
    assert map_main(["check", str(m), "--map", str(seed)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("tagvio map check: ") and "--camera" in err and err.count("\n") == 1, err
    cam = seed.parents[1] / "cameras/default.yaml"
    assert map_main(["check", str(m), "--map", str(seed), "--camera", str(cam)]) == 1
    assert "missing.csv" in capsys.readouterr().err
