"""A tag that is not where the map says must not move the pose (issue 18, item 1).

Data: the TagSLAM recordings of tests/data/tagslam (test 17: 3 tags in every frame, test 16:
4-5, test 1: a fisheye, 1-4 tags, starting on one tag alone), imported as in test_tagslam.py.
Steps: run ``tagvio estimate`` with the true map, then with one tag moved in the map by 5, 10
and 25 m (or with the detections of one tag relabelled as another id: a second print of that
id elsewhere); compare the poses by stamp; run ``tagvio map check`` on the wrong case.

Independent references: the unmodified run (true map), and the ORACLE run: the same
recording with the wrong tag's detections deleted, on the true map (what a perfect
rejection of that tag gives).

Every case: no pose more than 5 cm from the unmodified run (the issue's bound). Multitag
holds a track begun without a motion prior beside a contradicting tag until one frame's
position sigma is <= 1.5 cm or two or more tags agree and none contradicts them (flag
``contested_start``, services/estimator/README.md "Contested start"); those held frames all
come before the first pose, and are the only frames the oracle has that the wrong case lacks.

Moved tag (measured 2026-12-18, identical for 5, 10 and 25 m): the tag is quarantined, then
re-learned where the images put it (relearn.py: 30 agreeing frames beside >= 2 trusted tags)
and used there. Up to the frame it is re-learned in, every pose is the oracle's (within
1 mm) or held as a contested start; every later frame has a pose within 5 cm of the
unmodified run:

| case | re-learned in frame | contested start held | worst vs unmodified, whole run (oracle's own) |
|---|---:|---:|---:|
| test 17, tag 0 | 31 | 32 (frames 0-31) | 0.9 cm (3.5) |
| test 16, tag 2 | 31 | 32 (frames 0-31) | 0.1 cm (1.0) |
| test 1, tag 2 | 39 | 17 (of frames 3-22) | 3.0 cm (30.9) |
| test 17, tag 2 beside one good tag | 31 | 32 (frames 0-31) | 0.7 cm (7.8) |

Test 1 is the case the hold is for: tag 2 is the best-seen of 4 fisheye tags and, moved,
cannot be used until the images have said where it is; the other tags alone (the oracle)
are 4.6-14.6 cm off in frames 3-18 with a position sigma of 2.3-97 cm. Before the hold
those frames were published; now its first pose is frame 23 (sigma 1.0 cm; 22 frames
without a pose: tag 2 alone, no consensus, a jump held, the contested start). Tests 16 and
17 pay for it: sigma 4-5 cm with the wrong tag left out (0.6 and 2.0 cm off), so they
publish from frame 32, after the re-learning (3.2 s at 10 Hz; on the ground nothing flies on
the pose yet). No rule on the sigma, or on the ratio of the sigma without and with the wrong
tag's information (2.1-2.3 in test 1, 2.8-3.4 in test 17), tells those cases apart from
test 1 (tried 2026-12-17); mid-flight, with a prior, nothing is held by this rule.

Duplicated id (tag ``fake``'s detections carry id ``as_id``, a second print of that id at
tag ``fake``'s place): the second print's place is learned from the frames where the first
print fits the map and it does not (one id, two places; each detection is then solved at the
place that puts the camera nearest the previous pose). Up to then every pose is the
oracle's (tag ``fake`` deleted) or a contested start (one print of the id contradicts the
pose), every later one within 5 cm of the unmodified run:

| case | learned in frame | contested start held | worst vs unmodified, whole run (oracle's own) |
|---|---:|---:|---:|
| test 17, tag 0 printed as 2 | 31 | 32 | 0.9 cm (3.5) |
| test 16, tag 4 printed as 0 | 31 | 32 | 0.2 cm (2.0) |
| test 1, tag 1 printed as 2 | 51 | 8 (frames 1-8) | 4.5 cm (13.9) |

Test 1's frames over 5 cm before the hold (1: 9.5 cm, tags 1 and 2 only; 4: 5.2 cm) are
held now; frame 9 (tags 0 and 2, both agreeing) releases it.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from apps.mapcli import main as map_main
from services.estimator.cli import estimates, main, read_poses
from tagvio.camera_model import load_camera
from tagvio.tagmap import load_map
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


def _wrong_run(
    folder: Path, tag_map: Path, detections: Path
) -> tuple[dict[int, np.ndarray], list[int], int, set[int]]:
    """(poses by stamp, every frame's stamp, index of the frame the wrong tag was re-learned in,
    the stamps held as a contested start).

    Through ``estimates`` (the generator behind ``tagvio estimate``), for its flags.
    """
    poses, stamps, relearned, contested = {}, [], [], set()
    stream = estimates(
        tag_map=load_map(tag_map), camera=load_camera(folder / "camera.yaml"), detections=detections,
        estimator="multitag",
    )  # fmt: skip
    for k, (vp, flags, _) in enumerate(stream):
        stamps.append(vp["stamp_ns"])
        if vp["valid"]:
            poses[vp["stamp_ns"]] = np.array(vp["p"])
        elif "contested_start" in flags:
            contested.add(vp["stamp_ns"])
        relearned += [k] * flags.count("tag_relearned")
    assert len(relearned) == 1, relearned  # re-learned once, and never quarantined again
    return poses, stamps, relearned[0], contested


def _relearned(oracle, wrong, base, stamps: list[int], k: int, contested: set[int], bound_m: float) -> float:
    """Up to frame k (re-learned there) the oracle's poses or a contested start; after it every pose
    within bound_m of base.

    The only frames up to k without the oracle's pose are held as a contested start, and all
    of those come before the first pose published. Returns the largest difference from base
    after frame k.
    """
    early = stamps[: k + 1]
    for s in early:
        if s in wrong:
            assert s in oracle and np.linalg.norm(wrong[s] - oracle[s][:3]) <= 0.001, ("vs the oracle", s)
        elif s in oracle:
            assert s in contested, ("a frame lost that is no contested start", stamps.index(s))
    if contested:
        assert max(stamps.index(s) for s in contested) < min(stamps.index(s) for s in wrong), (
            "a contested start held after the first pose"
        )
    late = [s for s in stamps[k + 1 :] if s in base]
    assert all(s in wrong for s in late), "a frame after re-learning without a pose"
    worst = max(float(np.linalg.norm(base[s][:3] - wrong[s][:3])) for s in late)
    assert worst <= bound_m, ("after re-learning, vs the unmodified run", worst)
    return worst


def _check(folder: Path, tag_map: Path, detections: Path, capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    rc = map_main(["check", str(detections), "--map", str(tag_map), "--camera", str(folder / "camera.yaml")])
    out = capsys.readouterr().out
    assert rc == 3, out
    return out


@pytest.mark.parametrize(
    ("test", "tag", "relearned_in", "held"),
    [("test_17", 0, 31, 32), ("test_16", 2, 31, 32), ("test_1", 2, 39, 17)],
)
@pytest.mark.parametrize("offset_m", [5.0, 10.0, 25.0])
def test_a_moved_tag_does_not_move_the_pose_is_relearned_and_named(
    imported, tmp_path, capsys, test, tag, relearned_in, held, offset_m
):
    """One tag moved in the map: no pose more than 5 cm from the true map's; until it is
    re-learned the oracle's poses or a contested start (``held`` frames at most), every later
    pose within 5 cm of the true map's; ``map check`` names it."""
    folder = imported[test]
    det = folder / "detections.csv"
    base = read_poses(folder / "base.csv")
    wrong = _moved_map(folder, tag, offset_m, tmp_path / "moved.yaml")
    moved, stamps, k, contested = _wrong_run(folder, wrong, det)
    assert k <= relearned_in
    _relearned(_oracle(folder, det, tag, tmp_path / "oracle.csv"), moved, base, stamps, k, contested, 0.05)
    assert _worst(base, moved)[0] <= 0.05
    assert len(contested) <= held, len(contested)
    out = _check(folder, wrong, det, capsys)
    seen = re.search(rf"tag {tag} moved: seen (\d+\.\d+) m from its map position", out)
    assert seen and abs(float(seen.group(1)) - offset_m) <= 0.02, out  # (test 1: 24.99 for 25)
    assert out.count(" moved: ") == 1 and "duplicate" not in out, out
    assert "; re-learned by the estimator at [" in out, out


@pytest.mark.parametrize(
    ("test", "fake", "as_id", "relearned_in", "held"),
    [("test_17", 0, 2, 31, 32), ("test_16", 4, 0, 31, 32), ("test_1", 1, 2, 51, 8)],
)
def test_a_duplicated_id_does_not_move_the_pose_its_second_place_is_learned_and_named(
    imported, tmp_path, capsys, test, fake, as_id, relearned_in, held
):
    """Tag ``fake``'s detections carry id ``as_id`` (a second print of it): the oracle's poses until
    the second print's place is learned, within 5 cm of the unmodified run after; named duplicate."""
    folder = imported[test]
    base = read_poses(folder / "base.csv")
    det = _rewrite(
        folder / "detections.csv",
        tmp_path / "dup.csv",
        lambda _k, row: [row[0], str(as_id), *row[2:]] if int(row[1]) == fake else row,
    )
    dup, stamps, k, contested = _wrong_run(folder, folder / "map.yaml", det)
    assert k <= relearned_in
    oracle = _oracle(folder, folder / "detections.csv", fake, tmp_path / "oracle.csv")
    _relearned(oracle, dup, base, stamps, k, contested, 0.05)
    worst, lost = _worst(base, dup)
    assert worst <= 0.05 and lost == len(contested) <= held, (worst, lost, len(contested))
    out = _check(folder, folder / "map.yaml", det, capsys)
    assert f"tag {as_id} duplicate: fits its map position in" in out and "seen twice in one frame" in out, out
    assert "; re-learned by the estimator at [" in out, out


def test_a_moved_tag_beside_one_good_tag_does_not_teleport(imported, tmp_path):
    """test_17, tag 2 moved 25 m, tag 4 dropped in every other block of 40 frames (moved + one good tag).

    Result: re-learned in frame 31 (the first block: tags 0 and 4 fix the pose); frames 0-31
    held as a contested start (sigma 5 cm beside the moved tag), every later frame with a
    pose within 0.7 cm of the true map's run on the same detections (the oracle alone: 7.8
    cm, a lone good tag's pose against the two-tag one in the blocks without tag 4).
    """
    folder = imported["test_17"]
    det = _rewrite(
        folder / "detections.csv",
        tmp_path / "two.csv",
        lambda k, row: None if (k // 40) % 2 == 1 and int(row[1]) == 4 else row,
    )
    base = _estimate(folder, folder / "map.yaml", det, tmp_path / "base.csv")
    wrong = _moved_map(folder, 2, 25.0, tmp_path / "moved.yaml")
    moved, stamps, k, contested = _wrong_run(folder, wrong, det)
    assert k <= 31  # (within the first block, where tags 0 and 4 fix the pose)
    _relearned(_oracle(folder, det, 2, tmp_path / "oracle.csv"), moved, base, stamps, k, contested, 0.05)
    worst, lost = _worst(base, moved)
    assert worst <= 0.05 and lost == len(contested) <= 32, (worst, lost, len(contested))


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
