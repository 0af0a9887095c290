"""A synthetic flight as tagvio messages, for the viz tests, demos and the live load test.

``synthetic_flight`` flies a circle over a map and emits, in arrival order, what a real stack
would publish: Truth (50 Hz), Setpoint (20 Hz), Frame (rendered with tagvio.raster), Detections
(tag corners projected from the truth pose), VisionPose (per-tag candidates with one rejected
outlier per frame, a covariance) and EKF Odometry. Numbers are plausible, not estimated:
nothing here runs a detector or an estimator.

``python -m services.viz.synthetic OUT.rrd`` writes the viz view of such a flight.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio import keys
from tagvio.camera_model import CameraModel
from tagvio.geometry import invert, rot_to_quat, transform
from tagvio.raster import draw_tag
from tagvio.tagmap import TagMap
from tagvio.wire import header

Item = tuple[str, dict[str, Any], int]
T0_NS = 1_800_000_000_000_000_000


def _rz(yaw: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def circle_pose(
    t: float, centre: Sequence[float], radius: float, period: float, alt: float
) -> NDArray[np.float64]:
    """T_WB on a circle at height ``alt`` above the floor (z = -alt), yaw along the tangent."""
    a = 2 * math.pi * t / period
    p = [centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a), -alt]
    return transform(_rz(a + math.pi / 2), p)


_CORNERS: dict[int, tuple[TagMap, NDArray[np.float64]]] = {}


def _corners(tag_map: TagMap) -> NDArray[np.float64]:
    hit = _CORNERS.get(id(tag_map))
    if hit is None or hit[0] is not tag_map:
        hit = _CORNERS[id(tag_map)] = (
            tag_map,
            np.stack([tag_map.tags[i].corners_world() for i in tag_map.ids()]),
        )
    return hit[1]


def visible_tags(
    tag_map: TagMap, cam: CameraModel, T_WC: NDArray[np.float64], limit: int = 12
) -> list[tuple[int, NDArray[np.float64], NDArray[np.float64]]]:
    """(id, T_CA, corners px) of the tags whose 4 corners project inside the image, nearest first."""
    T_CW = invert(T_WC)
    ids = tag_map.ids()
    corners_W = _corners(tag_map)  # (N, 4, 3), in ids order
    corners_C = corners_W @ T_CW[:3, :3].T + T_CW[:3, 3]
    front = np.all(corners_C[:, :, 2] > 0.05, axis=1)
    idx = np.flatnonzero(front)
    if not len(idx):
        return []
    px = cam.project(corners_C[idx].reshape(-1, 3)).reshape(-1, 4, 2)
    inside = np.all(
        (px[..., 0] > 2) & (px[..., 0] < cam.width - 3) & (px[..., 1] > 2) & (px[..., 1] < cam.height - 3),
        axis=1,
    )
    out = []
    for k in np.flatnonzero(inside):
        tag = tag_map.tags[ids[idx[k]]]
        out.append((tag.id, T_CW @ tag.T_WA, px[k]))
    out.sort(key=lambda x: float(np.linalg.norm(x[1][:3, 3])))
    return out[:limit]


def render(tag_map: TagMap, cam: CameraModel, tags: list[tuple[int, NDArray[np.float64], Any]]) -> bytes:
    """A mono8 image of the given tags (grey floor, tags drawn through their homographies)."""
    canvas = np.full((cam.height, cam.width), 0.55, dtype=np.float32)
    for tag_id, T_CA, _ in tags:
        s = tag_map.tags[tag_id].size
        H = cam.K @ np.column_stack([s * T_CA[:3, 0], s * T_CA[:3, 1], T_CA[:3, 3]])
        draw_tag(canvas, tag_map.family, tag_id, H)
    return np.clip(canvas * 255.0 + 0.5, 0, 255).astype(np.uint8).tobytes()


@dataclass(frozen=True)
class _Flight:
    """The settings of one synthetic flight that every frame needs."""

    tag_map: TagMap
    cam: CameraModel
    T_BC: NDArray[np.float64]
    vehicle: str
    estimator: str
    frames_every: int
    centre: NDArray[np.float64]
    radius: float
    period_s: float
    alt: float


class _Messages:
    """Message headers with one seq counter per schema (as each publisher numbers its own)."""

    def __init__(self) -> None:
        self.seq: dict[str, int] = {}

    def __call__(self, schema: str, stamp_ns: int, src: str, **fields: Any) -> dict[str, Any]:
        self.seq[schema] = self.seq.get(schema, 0) + 1
        m = header(schema, stamp_ns=stamp_ns, seq=self.seq[schema], source=src)
        m.update(fields)
        return m


def _detected_tags(tag_map: TagMap, tags: list[tuple[int, Any, Any]], rng: np.random.Generator) -> list[Any]:
    """Detections' tag entries: the projected corners with 0.2 px of noise."""
    det_tags = []
    for tag_id, _T_CA, px in tags:
        noisy = px + rng.normal(0, 0.2, px.shape)
        det_tags.append(
            {
                "id": int(tag_id),
                "hamming": 0,
                "decision_margin": 80.0,
                "center_px": [float(v) for v in noisy.mean(axis=0)],
                "corners_px": [[float(a), float(b)] for a, b in noisy],
                "corners_undist_px": [[float(a), float(b)] for a, b in noisy],
                "size_m": tag_map.tags[tag_id].size,
            }
        )
    return det_tags


def _vision_pose(
    msg: _Messages, stamp: int, p: NDArray[np.float64], q: NDArray[np.float64], det_tags: list[Any], rng: Any
) -> dict[str, Any]:
    """A VisionPose near truth: one candidate per tag, the last one an outlier with a reason."""
    cands = [
        {"id": d["id"], "p": list(p + rng.normal(0, 0.01, 3)), "q": list(q), "inlier": True, "reason": ""}
        for d in det_tags
    ]
    if cands:
        cands[-1]["p"] = list(p + np.array([0.25, -0.18, 0.12]))
        cands[-1]["inlier"] = False
        cands[-1]["reason"] = "iqr: outside fence"
    p_vo = p + rng.normal(0, 0.008, 3)
    cov = np.diag([1e-4, 1.5e-4, 4e-4, 1e-5, 1e-5, 1e-5]).reshape(-1)
    n_used = sum(c["inlier"] for c in cands)
    return msg(
        "tagvio.VisionPose/1",
        stamp,
        "estimator",
        estimator="iqr+fir",
        valid=bool(n_used),
        p=list(p_vo),
        q=list(q),
        cov=[float(c) for c in cov],
        quality=80 if n_used else -1,
        n_used=int(n_used),
        n_tags=len(cands),
        reset_counter=0,
        compute_ms=float(rng.uniform(0.5, 1.5)),
        candidates=cands,
    )


def _frame_items(
    msg: _Messages,
    stamp: int,
    t_ns: int,
    i: int,
    fl: _Flight,
    T_WB: NDArray[np.float64],
    rng: np.random.Generator,
) -> Iterator[Item]:
    """What one camera frame causes, each with its arrival time.

    Frame (every ``frames_every``), Detections, VisionPose, Odometry and Setpoint.
    """
    tag_map, cam, vehicle = fl.tag_map, fl.cam, fl.vehicle
    t = t_ns * 1e-9
    p, q = T_WB[:3, 3], rot_to_quat(T_WB[:3, :3])
    tags = visible_tags(tag_map, cam, T_WB @ fl.T_BC)
    if i % fl.frames_every == 0:
        frame = msg(
            "tagvio.Frame/1",
            stamp,
            "camera",
            camera=cam.name,
            width=cam.width,
            height=cam.height,
            encoding="mono8",
            data=render(tag_map, cam, tags),
        )
        yield keys.image(vehicle, cam.name), frame, stamp + 3_000_000
    det_tags = _detected_tags(tag_map, tags, rng)
    det = msg(
        "tagvio.Detections/1",
        stamp,
        "detector",
        camera=cam.name,
        family=tag_map.family,
        tags=det_tags,
        detector_ms=float(rng.uniform(2.0, 4.0)),
    )
    yield keys.detections(vehicle), det, stamp + 8_000_000
    yield (
        keys.vo(vehicle, fl.estimator),
        _vision_pose(msg, stamp, p, q, det_tags, rng),
        stamp + 10_000_000,
    )
    p_ekf = p + np.array([0.01 * math.sin(t), 0.01 * math.cos(t), 0.005])
    odo = msg(
        "tagvio.Odometry/1",
        stamp + 12_000_000,
        "px4bridge",
        frame="local_frd",
        p=list(p_ekf),
        q=list(q),
        v=[math.nan] * 3,
        time_usec=int(t_ns / 1000) + 12_000,
    )
    yield keys.ekf_odometry(vehicle), odo, stamp + 13_000_000
    T_sp = circle_pose(t + 0.3, fl.centre, fl.radius, fl.period_s, fl.alt)
    sp = msg(
        "tagvio.Setpoint/1",
        stamp,
        "offboard",
        p=list(T_sp[:3, 3]),
        v=[0.0, 0.0, 0.0],
        a=[0.0, 0.0, 0.0],
        yaw=0.0,
        yaw_rate=0.0,
        phase="motion",
    )
    yield keys.setpoint(vehicle), sp, stamp + 1_000_000


def synthetic_flight(
    tag_map: TagMap,
    cam: CameraModel,
    T_BC: NDArray[np.float64],
    *,
    duration_s: float = 6.0,
    rate_hz: float = 20.0,
    radius: float = 0.8,
    alt: float = 1.0,
    period_s: float = 12.0,
    frames_every: int = 1,
    vehicle: str = keys.DEFAULT_VEHICLE,
    estimator: str = "main",
    seed: int = 1,
) -> Iterator[Item]:
    """Yield ``(key, msg, recv_ns)`` of a circular flight, in arrival order."""
    rng = np.random.default_rng(seed)
    lo, hi = tag_map.extent()
    centre = (lo + hi) / 2.0
    fl = _Flight(tag_map, cam, T_BC, vehicle, estimator, frames_every, centre, radius, period_s, alt)
    msg = _Messages()
    info = msg("tagvio.CameraInfo/1", T0_NS, "camera", **cam.to_message_fields())
    info["T_BC"] = [float(v) for v in T_BC.reshape(-1)]
    yield keys.camera_info(vehicle, cam.name), info, T0_NS
    n_truth = int(duration_s * 50)
    n_frames = int(duration_s * rate_hz)
    events: list[tuple[int, str, int]] = [(int(i * 2e7), "truth", i) for i in range(n_truth)]
    events += [(int(i * 1e9 / rate_hz) + 1000, "frame", i) for i in range(n_frames)]
    events.sort()
    a = 2 * math.pi / period_s
    for t_ns, kind, i in events:
        stamp = T0_NS + t_ns
        t = t_ns * 1e-9
        T_WB = circle_pose(t, centre, radius, period_s, alt)
        if kind == "frame":
            yield from _frame_items(msg, stamp, t_ns, i, fl, T_WB, rng)
            continue
        p, q = T_WB[:3, 3], rot_to_quat(T_WB[:3, :3])
        v = [-radius * a * math.sin(a * t), radius * a * math.cos(a * t), 0.0]
        truth = msg("tagvio.Truth/1", stamp, "sim", p=list(p), q=list(q), v=v, w=[0.0, 0.0, a], t_sim_ns=t_ns)
        yield keys.truth(vehicle), truth, stamp + 200_000


def main(argv: Sequence[str]) -> int:
    """Write the viz view of a synthetic flight: ``python -m services.viz.synthetic OUT.rrd``."""
    from services.viz.config import Config
    from services.viz.core import write_rrd
    from tagvio.tagmap import load_map
    from tagvio.vehicle import load_vehicle

    ap = argparse.ArgumentParser(prog="python -m services.viz.synthetic", description=__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--map", default="configs/maps/seed-737.yaml")
    ap.add_argument("--vehicle-model", default="qr01")
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--no-textures", action="store_true")
    a = ap.parse_args(list(argv))
    tag_map = load_map(a.map)
    veh = load_vehicle(a.vehicle_model)
    cam = CameraModel.simple(720, 480, 600.0, name=keys.DEFAULT_CAMERA)
    msgs = synthetic_flight(tag_map, cam, veh.T_BC, duration_s=a.duration, frames_every=4)
    counts = write_rrd(a.out, tag_map, None, None, msgs, config=Config(textures=not a.no_textures))
    print(counts)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
