"""Hand-made inputs for the estimator tests: maps, cameras and Detections built from poses."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from services.estimator.detections import detections_from_corners
from tagvio.camera_model import CameraModel
from tagvio.geometry import apply, exp_so3, invert, transform
from tagvio.tagmap import Tag, TagMap, build_map
from tagvio.wire import header

CAM = CameraModel.simple(720, 480, 600)


def floor_map(entries: list[tuple[int, float, float, float]]) -> TagMap:
    """A floor map from (id, size, x, y) with identity rotations."""
    return build_map([Tag(i, s, transform(np.eye(3), [x, y, 0.0])) for i, s, x, y in entries])


def looking_down(x: float, y: float, h: float, yaw: float = 0.0) -> np.ndarray:
    """T_WC of a nadir camera at height h (map z is down, camera z = map z)."""
    from scipy.spatial.transform import Rotation

    return transform(Rotation.from_rotvec([0, 0, yaw]).as_matrix(), [x, y, -h])


def det_from_pose(
    tag_map: TagMap,
    T_WC: np.ndarray,
    ids: list[int],
    *,
    stamp_ns: int = 10**18,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
    camera: CameraModel = CAM,
) -> dict[str, Any]:
    """Detections of the given ids seen from T_WC (pixels projected, optional noise)."""
    rng = rng or np.random.default_rng(0)
    T_CW = invert(T_WC)
    tags = []
    for i in ids:
        px = camera.project(apply(T_CW, tag_map.tags[i].corners_world()))
        tags.append((i, px + rng.normal(0, noise, px.shape) if noise else px))
    return detections_from_corners(stamp_ns, tags, camera, tag_map)


def det_with_body_positions(
    positions: dict[int, tuple[float, float, float]], sizes: dict[int, float], stamp_ns: int = 10**18
) -> tuple[dict[str, Any], TagMap]:
    """A Detections message whose per-tag body poses (identity T_BC) are exactly ``positions``.

    Every tag sits at the map origin region; its T_CA is chosen so that
    T_WB = T_WA · inv(T_CA) equals (position, identity rotation).
    """
    tm = floor_map([(i, sizes[i], 0.1 * k, 0.0) for k, i in enumerate(sorted(positions))])
    msg = header("tagvio.Detections/1", stamp_ns=stamp_ns, seq=0, source="test")
    tags = []
    for i in sorted(positions):
        T_WB = transform(np.eye(3), positions[i])
        T_CA = invert(T_WB) @ tm.tags[i].T_WA  # body = camera
        tags.append(
            {
                "id": i,
                "hamming": 0,
                "decision_margin": 50.0,
                "center_px": [0.0, 0.0],
                "corners_px": [[0.0, 0.0]] * 4,
                "corners_undist_px": [[0.0, 0.0]] * 4,
                "size_m": sizes[i],
                "poses": [{"p": T_CA[:3, 3].tolist(), "q": [1.0, 0.0, 0.0, 0.0], "reproj_err_px": 0.1}],
            }
        )
    msg.update(camera="down", family="tagStandard41h12", tags=tags, detector_ms=0.0)
    return msg, tm


def floor_views(
    tag_map: TagMap,
    cam: CameraModel,
    rng: np.random.Generator,
    n: int,
    corners: Callable[[int, int, np.ndarray], np.ndarray],
) -> tuple[list[tuple[int, list[tuple[int, np.ndarray]]]], list[dict[str, Any]]]:
    """Raw corners and Detections of n random downward views of a floor map, 0.4-1.0 m up.

    ``corners(k, tag_id, exact_px)`` makes frame k's detected corners of a tag from its
    exact projection (noise, a bias, a detector's mistake), drawing from ``rng`` if it needs.
    """
    from services.estimator.synth import visible_corners

    frames, dets = [], []
    lo, hi = tag_map.extent()
    for k in range(n):
        x, y = rng.uniform(lo[0] + 0.2, hi[0] - 0.2), rng.uniform(lo[1] + 0.2, hi[1] - 0.2)
        R = exp_so3([rng.normal(0, 0.03), rng.normal(0, 0.03), math.pi + rng.normal(0, 0.3)])
        T_WC = transform(R, [x, y, -rng.uniform(0.4, 1.0)])
        tags = [(tid, corners(k, tid, px)) for tid, px in sorted(visible_corners(tag_map, cam, T_WC).items())]
        stamp = 10**9 + k * 50_000_000
        frames.append((stamp, tags))
        dets.append(detections_from_corners(stamp, tags, cam, tag_map, seq=k))
    return frames, dets
