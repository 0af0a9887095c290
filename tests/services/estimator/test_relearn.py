"""Online re-learning of a quarantined tag's pose (relearn.py, multitag step 8).

Unit level (the fusion and its agreement rule) and through multitag on synthetic frames of
a 4-tag floor map whose tag 3 is 0.5 m from where the map says; the camera drifts over
the tags so that each frame sees them from a new viewpoint. Independent reference: the
true tag pose the frames are rendered from, and the camera pose they are rendered at.
"""

from __future__ import annotations

import re

import numpy as np

from services.estimator.factory import make_estimator
from services.estimator.relearn import Sample, TagRelearner, fuse
from tagvio.tagmap import Tag, TagMap, build_map
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down

TRUE = floor_map([(0, 0.128, 0.0, 0.0), (1, 0.128, 0.3, 0.0), (2, 0.128, 0.0, 0.3), (3, 0.128, 0.3, 0.3)])


def _moved(tag_map: TagMap, tid: int, dx: float) -> TagMap:
    """``tag_map`` with tag ``tid`` moved by dx along map x."""
    out = []
    for t in tag_map:
        T = t.T_WA.copy()
        if t.id == tid:
            T[0, 3] += dx
        out.append(Tag(t.id, t.size, T))
    return build_map(out)


def _view(k: int) -> np.ndarray:
    """T_WC of frame k: 1 m above the tags, drifting in a small circle (a new viewpoint each frame)."""
    a = 0.3 * k
    return looking_down(0.15 + 0.05 * np.cos(a), 0.15 + 0.05 * np.sin(a), 1.0, yaw=0.05 * np.sin(a))


def _sample(p: np.ndarray, sigma: float) -> Sample:
    T = np.eye(4)
    T[:3, 3] = p
    return Sample(T, np.eye(3) * sigma**2)


def test_fuse_is_the_information_weighted_mean_and_a_disagreeing_sample_restarts_the_run() -> None:
    """Two samples, sigmas 1 and 2 cm: the fused position is (4 a + b) / 5 (weights 1/sigma^2),
    its Mahalanobis^2 per sample as computed by hand; a sample 10 sigma off starts a new run."""
    a, b = np.array([1.0, 0.0, 0.0]), np.array([1.05, 0.0, 0.0])
    p, cov, d2 = fuse([_sample(a, 0.01), _sample(b, 0.02)])
    assert np.allclose(p, (4 * a + b) / 5) and np.allclose(cov, np.eye(3) * 0.01**2 * 0.8)
    assert np.allclose(d2, [(0.01 / 0.01) ** 2, (0.04 / 0.02) ** 2])
    rl = TagRelearner(frames=3, chi2=16.0, min_tags=2)
    run = rl._runs
    for _ in range(2):
        assert rl.add(7, _sample(a, 0.01)) is None
    assert rl.add(7, _sample(a + [0.1, 0, 0], 0.01)) is None
    assert len(run[7]) == 1  # the run restarted from the disagreeing sample


def _fly(est, world: TagMap, frames: range, rng: np.random.Generator) -> list[tuple[int, dict, list, list]]:
    """Feed frames rendered from ``world``; (k, VisionPose, flags, events) per frame."""
    out = []
    for k in frames:
        det = det_from_pose(
            world, _view(k), [0, 1, 2, 3], stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng
        )
        vp = est.update(det, None)
        assert vp["valid"] and np.linalg.norm(np.array(vp["p"]) - _view(k)[:3, 3]) < 0.02, k
        out.append((k, vp, list(est.last_flags), list(est.last_events)))
    return out


def _xyz(line: str, word: str) -> np.ndarray:
    m = re.search(rf"{word} \[([^\]]+)\]", line)
    assert m, line
    return np.array([float(x) for x in m.group(1).split(",")])


def test_a_moved_tag_is_relearned_readmitted_and_quarantined_again_when_it_moves_again() -> None:
    """Steps: the map says tag 3 is at (0.3, 0.3); the world has it 0.5 m further along x
    (40 frames), then 0.4 m further still (40 frames).
    Result: quarantined at frame 3, re-learned at frame 32 (30 samples, the first from the
    quarantining frame) within 5 mm
    of where the world has it (flag, a log line naming the tag and both places), then an
    inlier whose candidate says "re-learned"; after the second move it is quarantined again
    within 3 frames and re-learned at the new place 29 frames later. Every pose within 2 cm
    of the camera's (checked in _fly)."""
    wrong = _moved(TRUE, 3, 0.0)
    world1, world2 = _moved(TRUE, 3, 0.5), _moved(TRUE, 3, 0.9)
    est = make_estimator("multitag", wrong, np.eye(4), CAM)
    rng = np.random.default_rng(11)
    first = _fly(est, world1, range(40), rng)
    events = [(k, e) for k, _, _, ev in first for e in ev]
    assert [e.split(":")[0] for _, e in events] == ["tag 3 quarantined", "tag 3 re-learned"], events
    (kq, _), (kr, line) = events
    assert kq == 2 and kr == kq + 29  # (the quarantining frame is the first sample)
    assert np.linalg.norm(_xyz(line, "at") - world1.tags[3].T_WA[:3, 3]) < 0.005, line
    assert np.allclose(_xyz(line, "instead of"), wrong.tags[3].T_WA[:3, 3], atol=1e-3), line
    assert [k for k, _, fl, _ in first if "tag_relearned" in fl] == [kr]
    for _, vp, _, _ in first[kr + 1 :]:
        c3 = next(c for c in vp["candidates"] if c["id"] == 3)
        assert c3["inlier"] and c3["reason"].startswith("multitag: re-learned at"), c3
        assert vp["n_used"] == 4
    second = _fly(est, world2, range(40, 80), rng)
    events = [(k, e) for k, _, _, ev in second for e in ev]
    assert [e.split(":")[0] for _, e in events] == ["tag 3 quarantined", "tag 3 re-learned"], events
    (kq, _), (kr, line) = events
    assert kq <= 42 and kr == kq + 29
    assert np.linalg.norm(_xyz(line, "at") - world2.tags[3].T_WA[:3, 3]) < 0.005, line
    assert np.linalg.norm(_xyz(line, "instead of") - world1.tags[3].T_WA[:3, 3]) < 0.005, line


def test_relearn_frames_0_disables_it() -> None:
    """relearn_frames: 0 turns it off: the tag stays quarantined (left out) for good."""
    est = make_estimator("multitag", TRUE, np.eye(4), CAM, {"relearn_frames": 0})
    out = _fly(est, _moved(TRUE, 3, 0.5), range(40), np.random.default_rng(2))
    assert [e.split(":")[0] for _, _, _, ev in out for e in ev] == ["tag 3 quarantined"]
    assert all(vp["n_used"] == 3 for _, vp, _, _ in out[3:])


def test_a_second_print_of_an_id_is_learned_as_a_second_place_and_both_are_used() -> None:
    """Two prints of tag 3 in every frame, the second 0.5 m further along x. Result: the id is
    quarantined (one print misses the pose), the second print's place is learned from the
    frames where the first fits (log line "a second print at ... besides ..."), within 5 mm
    of where it is; after that both detections are inliers (5 tags used), poses within 2 cm."""
    est = make_estimator("multitag", TRUE, np.eye(4), CAM)
    rng = np.random.default_rng(4)
    other = _moved(TRUE, 3, 0.5)
    flags, events, used = [], [], []
    for k in range(50):
        det = det_from_pose(
            TRUE, _view(k), [0, 1, 2, 3], stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng
        )
        extra = det_from_pose(other, _view(k), [3], stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng)
        det["tags"] = det["tags"] + extra["tags"]
        vp = est.update(det, None)
        assert vp["valid"] and np.linalg.norm(np.array(vp["p"]) - _view(k)[:3, 3]) < 0.02
        flags += est.last_flags
        events += [(k, e) for e in est.last_events]
        used.append(vp["n_used"])
    assert flags.count("tag_relearned") == 1 and [e.split(":")[0] for _, e in events] == [
        "tag 3 quarantined",
        "tag 3 re-learned",
    ], events
    kr, line = events[1]
    assert (
        "a second print at" in line and np.linalg.norm(_xyz(line, "at") - other.tags[3].T_WA[:3, 3]) < 0.005
    )
    assert np.allclose(_xyz(line, "besides"), TRUE.tags[3].T_WA[:3, 3], atol=1e-3), line
    assert set(used[kr + 1 :]) == {5}, used
