"""A track begun beside a contradicting tag publishes nothing until it is precise or uncontested.

Synthetic frames (0.5 px corner noise) of four 64 mm tags 0.3 m apart; tag 403's map entry
is 0.5 m off, so it contradicts every pose of the other three. Seen from 1.4 m those three
fix the position to about 2.5 cm (largest sigma), from 1 m to about 1.2 cm. Independent
reference: the true camera pose the frames are rendered from.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.estimator.factory import make_estimator
from tagvio.tagmap import Tag, TagMap, build_map
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down

TRUE = floor_map(
    [(400, 0.064, 0.0, 0.0), (401, 0.064, 0.3, 0.0), (402, 0.064, 0.0, 0.3), (403, 0.064, 0.3, 0.3)]
)
ALL = [400, 401, 402, 403]


def _wrong() -> TagMap:
    """The true map with tag 403 0.5 m off along x."""
    off = np.zeros((4, 4))
    off[0, 3] = 0.5
    return build_map([Tag(t.id, t.size, t.T_WA + (off if t.id == 403 else 0.0)) for t in TRUE])


def _run(est: Any, views: list[tuple[float, list[int]]], rng: np.random.Generator, k0: int = 0) -> list[Any]:
    """(VisionPose, flags, events) of each (height m, tags in view) frame, 50 ms apart."""
    out = []
    for k, (h, ids) in enumerate(views, start=k0):
        T_WC = looking_down(0.15, 0.15, h)
        det = det_from_pose(TRUE, T_WC, ids, stamp_ns=10**18 + k * 50_000_000, noise=0.5, rng=rng)
        vp = est.update(det, None)
        if vp["valid"]:
            assert np.linalg.norm(np.array(vp["p"]) - T_WC[:3, 3]) < 0.1
        out.append((vp, list(est.last_flags), list(est.last_events)))
    return out


def test_a_contested_start_waits_for_a_precise_frame_then_the_track_is_never_held() -> None:
    """At 1.4 m with tag 403 in view: no pose (flag, reason, one log line); descending at 1 m/s,
    the first frame whose sigma is <= 1.5 cm is published; climbing back to 1.4 m, published."""
    est = make_estimator("multitag", _wrong(), np.eye(4), CAM)
    rng = np.random.default_rng(3)
    far = _run(est, [(1.4, ALL)] * 4, rng)
    assert [vp["valid"] for vp, _, _ in far] == [False] * 4
    assert all("contested_start" in flags for _, flags, _ in far)
    vp0 = far[0][0]
    assert vp0["quality"] == -1
    assert any("contested start" in c["reason"] for c in vp0["candidates"])
    held_lines = [e for _, _, ev in far for e in ev if "contradict" in e]
    assert len(held_lines) == 1 and "[403]" in held_lines[0] and "1.5 cm" in held_lines[0], held_lines
    down = _run(est, [(1.4 - 0.05 * i, ALL) for i in range(1, 11)], rng, k0=4)
    valid = [vp["valid"] for vp, _, _ in down]
    first = valid.index(True)
    assert 0 < first < 9 and all(valid[first:]), valid  # held while imprecise, then every frame
    sig = np.sqrt(np.linalg.eigvalsh(np.array(down[first][0]["cov"]).reshape(6, 6)[:3, :3])[-1])
    assert sig <= 0.015
    up = _run(est, [(0.9 + 0.05 * i, ALL) for i in range(1, 11)], rng, k0=14)
    assert all(vp["valid"] for vp, _, _ in up)
    assert all("contested_start" not in flags for _, flags, _ in up)


def test_a_contested_start_is_released_by_two_agreeing_tags_and_no_contradiction() -> None:
    """At 1.4 m: held while 403 is in view; the first frame without it (three tags agree) is
    published, and the track goes on with 403 in view again."""
    est = make_estimator("multitag", _wrong(), np.eye(4), CAM)
    res = _run(est, [(1.4, ALL), (1.4, ALL), (1.4, [400, 401, 402]), (1.4, ALL)], np.random.default_rng(4))
    assert [vp["valid"] for vp, _, _ in res] == [False, False, True, True]


def test_no_hold_without_a_contradiction_with_the_rule_off_or_without_the_jump_gate() -> None:
    """The same 1.4 m frames: the true map (nothing contradicts), contested_start_sigma_m 0, and
    the jump gate off (as ``--independent`` sets it) each publish every frame."""
    cases: list[tuple[TagMap, dict[str, float]]] = [
        (TRUE, {}),
        (_wrong(), {"contested_start_sigma_m": 0.0}),
        (_wrong(), {"jump_gate_m": 0.0, "jump_gate_rad": 0.0}),
    ]
    for tag_map, params in cases:
        est = make_estimator("multitag", tag_map, np.eye(4), CAM, params)
        res = _run(est, [(1.4, ALL)] * 3, np.random.default_rng(3))
        assert all(vp["valid"] for vp, _, _ in res), params
        assert all("contested_start" not in flags for _, flags, _ in res), params
