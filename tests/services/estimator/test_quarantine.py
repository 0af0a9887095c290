"""Per-tag consistency: a tag that keeps missing the pose of the others is left out, and comes back.

Unit level (quarantine.py) and through multitag on synthetic frames of the seed map: tag A's
map entry is 2 m off; it is seen with the others on every frame.
"""

from __future__ import annotations

import numpy as np

from services.estimator.factory import make_estimator
from services.estimator.quarantine import TagConsistency
from tagvio.tagmap import Tag, build_map
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down


def test_three_disagreements_in_a_row_quarantine_five_agreements_release() -> None:
    tc = TagConsistency(after=3, release=5)
    assert tc.judge({7: False, 8: True}) == [] and tc.judge({7: False}) == []
    assert tc.judge({7: True}) == []  # the run is broken: starts again
    events = [tc.judge({7: False}) for _ in range(3)]
    assert events[:2] == [[], []] and events[2][0].startswith("tag 7 quarantined:")
    assert tc.quarantined == {7}
    assert [tc.judge({7: True}) for _ in range(4)] == [[]] * 4 and tc.quarantined == {7}
    assert tc.judge({7: True})[0].startswith("tag 7 rejoins:") and tc.quarantined == set()


def test_disabled_never_quarantines() -> None:
    tc = TagConsistency(after=0, release=5)
    assert [tc.judge({7: False}) for _ in range(10)] == [[]] * 10 and not tc.quarantined


def test_multitag_quarantines_a_misplaced_tag_names_it_and_takes_it_back() -> None:
    """Steps: 4 tags in view, tag 3's map entry 0.5 m off, 6 frames; then the tag is
    put where the map says, 6 frames. Result: poses stay on the truth; from the
    3rd frame on tag 3 is quarantined (flag, log line naming it, candidate reason); once it
    fits it is fitted back into each frame's solve, and after 5 fitting frames it rejoins."""
    true_map = floor_map(
        [(0, 0.128, 0.0, 0.0), (1, 0.128, 0.3, 0.0), (2, 0.128, 0.0, 0.3), (3, 0.128, 0.3, 0.3)]
    )
    T_WC = looking_down(0.15, 0.15, 1.0)
    wrong = build_map(
        [Tag(t.id, t.size, t.T_WA + (np.diag([0, 0, 0, 0]) if t.id != 3 else _shift(0.5))) for t in true_map]
    )
    est = make_estimator("multitag", wrong, np.eye(4), CAM)
    rng = np.random.default_rng(3)
    events, reasons = [], []
    for k in range(6):
        det = det_from_pose(
            true_map, T_WC, [0, 1, 2, 3], stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng
        )
        out = est.update(det, None)
        assert out["valid"] and np.linalg.norm(np.array(out["p"]) - T_WC[:3, 3]) < 0.01
        events += est.last_events
        reasons.append(next(c["reason"] for c in out["candidates"] if c["id"] == 3))
    assert len(events) == 1 and events[0].startswith("tag 3 quarantined")
    assert "quarantined" in reasons[-1] and "moved, duplicated or misdecoded" in reasons[-1]
    assert "tag_quarantined" not in est.last_flags and "quarantined_tag_left_out" in est.last_flags
    inlier = []
    for k in range(6, 12):  # the tag is put where the map says: the world is now the map
        det = det_from_pose(wrong, T_WC, [0, 1, 2, 3], stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng)
        out = est.update(det, None)
        events += est.last_events
        inlier.append(next(c["inlier"] for c in out["candidates"] if c["id"] == 3))
    assert events[-1].startswith("tag 3 rejoins") and len(events) == 2
    assert all(inlier)  # while quarantined it joins the solve of each frame it fits (fit-in)


def _shift(dx: float) -> np.ndarray:
    S = np.zeros((4, 4))
    S[0, 3] = dx
    return S


def test_the_service_logs_the_tag_and_counts_it_in_health(caplog) -> None:
    """Through the service adapter on a real (loopback) Bus: the quarantine is one warning log
    line naming the tag, and Health counters ``tag_quarantined`` (once) and
    ``quarantined_tag_left_out`` (each frame after, until it is re-learned: relearn.py); the
    re-learning is one warning log line naming the tag and its old and new place, Health
    counter ``tag_relearned`` (once)."""
    import logging

    from services.estimator.config import Config
    from services.estimator.service import EstimatorService
    from tagvio.bus import Bus

    true_map = floor_map(
        [(0, 0.128, 0.0, 0.0), (1, 0.128, 0.3, 0.0), (2, 0.128, 0.0, 0.3), (3, 0.128, 0.3, 0.3)]
    )
    wrong = build_map([Tag(t.id, t.size, t.T_WA + (_shift(0.5) if t.id == 3 else 0.0)) for t in true_map])
    T_WC = looking_down(0.15, 0.15, 1.0)
    rng = np.random.default_rng(5)
    with (
        Bus("estimator", instance="estimator-test") as bus,
        caplog.at_level(logging.WARNING, "tagvio.estimator"),
    ):
        svc = EstimatorService(Config(), make_estimator("multitag", wrong, np.eye(4), CAM), bus)
        for k in range(40):
            det = det_from_pose(
                true_map, T_WC, [0, 1, 2, 3], stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng
            )
            assert svc.handle(det)["valid"]
        lines = [r.getMessage() for r in caplog.records if "quarantined" in r.getMessage()]
        assert len(lines) == 1 and lines[0].startswith("tag 3 quarantined"), lines
        assert bus.stats.counter("tag_quarantined") == 1
        assert bus.stats.counter("quarantined_tag_left_out") == 29  # frames 4-32: re-learned in 32
        lines = [r.getMessage() for r in caplog.records if "re-learned" in r.getMessage()]
        assert len(lines) == 1 and lines[0].startswith("tag 3 re-learned: at [0.3"), lines
        assert "instead of [0.800, 0.300, 0.000] (0.50 m away)" in lines[0], lines
        assert bus.stats.counter("tag_relearned") == 1
