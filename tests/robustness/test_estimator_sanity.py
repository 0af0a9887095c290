"""Estimator sanity under hostile detection sequences, and NaN never reaching MAVLink.

1. Every estimator (thesis chains, +fir, multitag with each temporal stage) is driven through
   one sequence of Detections over the seed-737 map: clean frames, displaced-corner outliers,
   gaps (1 s while still; 2 s during which the vehicle moved 1.5 m), misdecoded ids (a tag's
   corners reported under another map id, alone and among good tags), single-tag frames.
   Contract: between consecutive valid VisionPoses the pose never jumps (> 0.3 m or > 0.5 rad,
   the jump gate) unless reset_counter changed; no pose field is ever non-finite; a lone
   misdecoded tag within prior_max_age_s of a good pose gives no pose at all (the jump gate
   holds it, and the next good frame drops it).
2. Hostile VisionPose fields go into the px4bridge core (linked to a FakePX4 peer); every
   byte it produces is parsed as MAVLink: no ODOMETRY carries a NaN/inf position, attitude or
   covariance entry (NaN is allowed only where MAVLink means "unknown": velocity, rates,
   velocity_covariance[0]).
"""

from __future__ import annotations

import copy
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from services.estimator.detections import detections_from_corners
from services.estimator.factory import make_estimator
from tagvio.camera_model import CameraModel
from tagvio.geometry import apply, invert, quat_angle, transform
from tagvio.tagmap import load_map

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "services" / "px4bridge"))
from px4bridge_peer import make_lockstep  # noqa: E402

REPO = HERE.parents[1]
MAP = load_map(REPO / "configs" / "maps" / "seed-737.yaml")
CAM = CameraModel.simple(720, 480, 500)
IDS = np.array([t.id for t in MAP])
CORNERS_W = {t.id: t.corners_world() for t in MAP}
JUMP_M, JUMP_RAD = 0.3, 0.5


def _T_WC(x: float, y: float, h: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), [x, y, -h])


ALL_W = np.concatenate([CORNERS_W[i] for i in IDS])


def _visible(T_WC: np.ndarray) -> list[tuple[int, np.ndarray]]:
    pc = apply(invert(T_WC), ALL_W).reshape(-1, 4, 3)
    near = np.nonzero(np.all(pc[:, :, 2] > 0.1, axis=1))[0]
    px = CAM.project(pc[near].reshape(-1, 3)).reshape(-1, 4, 2)
    inside = np.all(
        (px[..., 0] > 5) & (px[..., 0] < CAM.width - 5) & (px[..., 1] > 5) & (px[..., 1] < CAM.height - 5),
        axis=1,
    )
    return [(int(IDS[near[n]]), px[n]) for n in np.nonzero(inside)[0]]


def _sequence(seed: int = 0) -> list[tuple[str, dict[str, Any]]]:
    """(label, Detections) at 30 Hz along a slow path with every kind of trouble."""
    rng = np.random.default_rng(seed)
    frames: list[tuple[str, dict[str, Any]]] = []
    t_ns = 1_700_000_000_000_000_000
    dt = 1 / 30
    x, y = 1.5, 1.2

    def emit(label: str, tags: list[tuple[int, np.ndarray]]) -> None:
        frames.append((label, detections_from_corners(t_ns, tags, CAM, MAP)))

    for k in range(220):
        t_ns += round(dt * 1e9)
        t = k * dt
        if 60 <= k < 90:
            continue  # 1 s gap, vehicle still (x, y frozen)
        if 130 <= k < 190:
            x += 1.5 / 60  # 2 s gap while flying 1.5 m
            continue
        x += 0.2 * dt * (1 if k < 130 else -0.3)
        yaw = 0.2 * math.sin(0.5 * t)
        T = _T_WC(x, y, 1.0 + 0.1 * math.sin(t), yaw)
        tags = [(i, px + rng.normal(0, 0.3, px.shape)) for i, px in _visible(T)]
        if not tags:
            continue
        label = "clean"
        if k % 17 == 5 and len(tags) > 3:  # one displaced-corner outlier
            j = int(rng.integers(len(tags)))
            px = tags[j][1].copy()
            px[int(rng.integers(4))] += rng.normal(0, 30, 2)
            tags[j] = (tags[j][0], px)
            label = "outlier corner"
        elif k % 23 == 7:  # misdecoded id: the biggest tag's corners under another id
            j = max(range(len(tags)), key=lambda n: MAP.get(tags[n][0]).size)
            wrong = int(rng.choice(np.setdiff1d(IDS, [tags[j][0]])))
            tags[j] = (wrong, tags[j][1])
            label = "misdecoded id"
        elif k % 29 == 3:  # a lone misdecoded tag
            wrong = int(rng.choice(np.setdiff1d(IDS, [tags[0][0]])))
            tags = [(wrong, tags[0][1])]
            label = "lone misdecoded"
        elif k % 31 == 11:
            tags = tags[:1]
            label = "single tag"
        emit(label, tags)
    return frames


SEQ = _sequence()
SPECS = ["jbo", "two-size", "iqr", "euc", "mean", "iqr+fir", "two-size+iqr+euc+fir", "multitag"]
SPECS += [
    {"method": "multitag", "params": {"temporal": "fir"}},
    {"method": "multitag", "params": {"temporal": "cv"}},
]


def _finite_pose(vp: dict[str, Any]) -> bool:
    return all(math.isfinite(v) for v in [*vp["p"], *vp["q"], *vp["cov"]])


@pytest.mark.parametrize(
    "spec", SPECS, ids=lambda s: s if isinstance(s, str) else f"multitag-{s['params']['temporal']}"
)
def test_no_jump_without_reset_counter(spec: Any) -> None:
    est = make_estimator(copy.deepcopy(spec), MAP, camera=CAM)
    prev: tuple[str, dict[str, Any]] | None = None
    jumps, resets, valid = [], 0, 0
    lone_bad: list[int] = []  # quality of the valid poses made from a lone misdecoded tag
    for label, det in SEQ:
        vp = est.update(copy.deepcopy(det), None)
        assert _finite_pose(vp), (label, vp)
        if not vp["valid"]:
            continue
        valid += 1
        if label == "lone misdecoded":
            lone_bad.append(vp["quality"])
        if prev is not None:
            pl, pv = prev
            dp = float(np.linalg.norm(np.subtract(vp["p"], pv["p"])))
            dr = float(quat_angle(np.asarray(vp["q"]), np.asarray(pv["q"])))
            if vp["reset_counter"] != pv["reset_counter"]:
                resets += 1
            elif dp > JUMP_M or dr > JUMP_RAD:
                jumps.append(f"{pl} -> {label}: {dp:.2f} m {math.degrees(dr):.0f} deg at {det['stamp_ns']}")
        prev = (label, vp)
    print(
        f"\n{spec}: {valid} valid poses of {len(SEQ)} frames, {resets} resets, {len(jumps)} silent jumps; "
        f"lone misdecoded tag: {len(lone_bad)} wrong poses published, quality max {max(lone_bad, default=None)}"
    )
    assert valid > len(SEQ) // 2
    assert not jumps, jumps[:5]
    assert not lone_bad, f"{len(lone_bad)} poses from a lone misdecoded tag were published"


# -- NaN never reaches MAVLink ------------------------------------------------------------------

hostile_num = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e-320, 0.0]),
)


def _base_pose(stamp_ns: int) -> dict[str, Any]:
    from tagvio import wire

    msg = wire.header("tagvio.VisionPose/1", stamp_ns=stamp_ns, seq=1, source="fuzz")
    msg.update(
        estimator="fuzz",
        valid=True,
        p=[1.0, 2.0, -1.0],
        q=[1.0, 0.0, 0.0, 0.0],
        v=[0.1, 0.0, 0.0],
        cov=list(np.diag([1e-4] * 6).ravel()),
        quality=80,
        n_used=3,
        n_tags=3,
        reset_counter=0,
        compute_ms=1.0,
        candidates=[],
    )
    return msg


@pytest.fixture(scope="module")
def linked_bridge() -> Any:
    ls = make_lockstep()
    ls.run(2.0, dt_s=0.01)
    assert ls.core.link_up
    return ls


FIELDS = ["p", "q", "v", "cov", "quality", "reset_counter", "stamp_ns", "valid"]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(
            st.sampled_from(FIELDS), st.integers(0, 35), st.one_of(hostile_num, st.integers(-(2**40), 2**40))
        ),
        min_size=1,
        max_size=4,
    )
)
def test_nan_never_reaches_mavlink(linked_bridge: Any, edits: list[tuple[str, int, Any]]) -> None:
    ls = linked_bridge
    ls.clock.advance(0.001)
    msg = _base_pose(ls.clock.now_ns() - 10_000_000)
    for name, idx, value in edits:
        if isinstance(msg[name], list):
            msg[name][idx % len(msg[name])] = value
        else:
            msg[name] = value
    try:
        out = ls.core.on_vision_pose(msg)
    except (TypeError, ValueError, OverflowError) as err:  # pragma: no cover - a finding
        raise AssertionError(f"the bridge core raised {err!r} on {edits}") from err
    out += ls.core.tick()
    parser = mavlink.MAVLink(None)
    for pkt in out:
        for m in parser.parse_buffer(pkt) or []:
            assert m.get_type() != "BAD_DATA"
            if m.get_type() != "ODOMETRY":
                continue
            vals = [m.x, m.y, m.z, *m.q, *m.pose_covariance, *m.velocity_covariance[1:]]
            assert all(math.isfinite(v) for v in vals), (edits, m)
            assert abs(math.sqrt(sum(c * c for c in m.q)) - 1) < 1e-5
            assert 0 <= m.quality <= 100
