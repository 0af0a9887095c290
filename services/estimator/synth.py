"""Synthetic detections with known truth: map corners projected from random poses.

Used by the tests, the benchmark and ``python -m services.estimator.evaluate``. A frame is
built exactly as the live pipeline sees one: world corners -> camera (CameraModel.project,
with distortion) -> Gaussian corner noise -> :func:`detections_from_corners` (undistort,
IPPE per tag). Faults: a tag reported with another id of the map (misdecode), or one of
its corners displaced by ``displace_px``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.estimator.detections import detections_from_corners
from tagvio.camera_model import CameraModel
from tagvio.geometry import apply, exp_so3, invert, transform
from tagvio.tagmap import TagMap

F64 = NDArray[np.float64]


@dataclass
class Frame:
    """One synthetic frame: the message, the truth and what was done to it."""

    det: dict[str, Any]
    T_WB: F64
    T_WC: F64
    inlier_ids: list[int]
    faults: dict[int, str] = field(default_factory=dict)  # reported id -> "misdecoded" | "displaced"


def random_camera_pose(
    rng: np.random.Generator, tag_map: TagMap, alt: tuple[float, float], tilt_deg: float
) -> F64:
    """T_WC looking down (camera z = map +z, into the floor) from above the map, tilted and yawed."""
    lo, hi = tag_map.extent()
    x = rng.uniform(lo[0] + 0.3, hi[0] - 0.3)
    y = rng.uniform(lo[1] + 0.3, hi[1] - 0.3)
    h = rng.uniform(*alt)
    yaw = rng.uniform(-np.pi, np.pi)
    tilt = np.radians(rng.uniform(0, tilt_deg))
    az = rng.uniform(-np.pi, np.pi)
    R_yaw = exp_so3([0.0, 0.0, yaw])
    R_tilt = exp_so3([tilt * np.cos(az), tilt * np.sin(az), 0.0])
    return transform(R_tilt @ R_yaw, [x, y, -h])


def visible_corners(
    tag_map: TagMap, camera: CameraModel, T_WC: F64, margin_px: float = 4.0, min_side_px: float = 8.0
) -> dict[int, F64]:
    """Noise-free raw pixels (4, 2) of every tag fully in view.

    In view means inside the image and inside the lens model's monotonic range: a polynomial
    distortion folds points far outside the field of view back into the image (the seed
    camera maps a tag 0.6 m off-axis to a skewed quad in the middle of the frame), so a
    corner whose pixel does not undistort back to its own ray is not seen.
    """
    T_CW = invert(T_WC)
    ids = tag_map.ids()
    out: dict[int, F64] = {}
    C = np.array([tag_map.tags[i].corners_world() for i in ids])  # (N, 4, 3)
    Xc = apply(T_CW, C.reshape(-1, 3)).reshape(-1, 4, 3)
    front = np.nonzero((Xc[:, :, 2] > 0.05).all(axis=1))[0]
    if not len(front):
        return out
    pts = Xc[front].reshape(-1, 3)
    px = camera.project(pts).reshape(-1, 4, 2)
    back = (camera.normalize(px.reshape(-1, 2)) - pts[:, :2] / pts[:, 2:]).reshape(-1, 4, 2)
    ray_ok = (np.abs(back) * np.array([camera.fx, camera.fy]) < 0.5).all(axis=(1, 2))
    lo, hi = margin_px, np.array([camera.width, camera.height]) - 1 - margin_px
    inside = ((px >= lo) & (px <= hi)).all(axis=(1, 2))
    big = np.linalg.norm(px[:, 0] - px[:, 1], axis=1) >= min_side_px
    for j in np.nonzero(ray_ok & inside & big)[0]:
        out[ids[front[j]]] = px[j]
    return out


def make_frame(
    rng: np.random.Generator,
    tag_map: TagMap,
    camera: CameraModel,
    T_BC: F64,
    *,
    stamp_ns: int,
    noise_px: float = 0.3,
    p_misdecode: float = 0.0,
    p_displace: float = 0.0,
    displace_px: float = 12.0,
    alt: tuple[float, float] = (0.6, 1.6),
    tilt_deg: float = 25.0,
    T_WC: F64 | None = None,
    max_tags: int | None = None,
) -> Frame:
    """One frame from a random (or the given) pose; faults drawn per tag."""
    T_CB = invert(T_BC)
    if T_WC is None:
        T_WC = random_camera_pose(rng, tag_map, alt, tilt_deg)
    vis = visible_corners(tag_map, camera, T_WC)
    ids = sorted(vis)
    if max_tags is not None and len(ids) > max_tags:
        ids = sorted(rng.choice(ids, size=max_tags, replace=False).tolist())
    all_ids = tag_map.ids()
    reported: list[tuple[int, F64]] = []
    faults: dict[int, str] = {}
    inliers: list[int] = []
    used = set(ids)
    for tid in ids:
        px = vis[tid] + rng.normal(0.0, noise_px, size=(4, 2))
        u = rng.uniform()
        if u < p_misdecode:
            other = int(rng.choice(all_ids))
            while other in used:
                other = int(rng.choice(all_ids))
            used.add(other)
            reported.append((other, px))
            faults[other] = "misdecoded"
            continue
        if u < p_misdecode + p_displace:
            k = int(rng.integers(4))
            ang = rng.uniform(0, 2 * np.pi)
            px = px.copy()
            px[k] += displace_px * np.array([np.cos(ang), np.sin(ang)])
            faults[tid] = "displaced"
            reported.append((tid, px))
            continue
        reported.append((tid, px))
        inliers.append(tid)
    det = detections_from_corners(stamp_ns, reported, camera, tag_map, source="synth")
    return Frame(det=det, T_WB=T_WC @ T_CB, T_WC=T_WC, inlier_ids=inliers, faults=faults)


def crb_body_position(
    tag_map: TagMap, camera: CameraModel, T_WC: F64, T_BC: F64, ids: list[int], sigma_px: float
) -> F64:
    """Cramer-Rao bound (3x3) of the body position from the noisy corners of ``ids``.

    Fisher information of the ideal-pinhole corner pixels (undistorted: the estimator
    works in undistorted pixels; the undistortion's noise scaling is neglected) about the
    6 pose parameters, inverted and propagated to p_WB.
    """
    from services.estimator.methods.multitag import Projector
    from tagvio.geometry import skew

    T_CW = invert(T_WC)
    X = np.concatenate([tag_map.tags[i].corners_world() for i in ids])
    Xc = apply(T_CW, X)
    J = Projector(camera.K).jacobian(Xc).reshape(-1, 6)
    cov = np.linalg.inv(J.T @ J) * sigma_px**2
    R = T_CW[:3, :3]
    p_CB = invert(T_BC)[:3, 3]
    A = np.hstack([-R.T, R.T @ skew(p_CB)])
    return A @ cov @ A.T
