"""Raw corners -> a ``tagvio.Detections/1``-like dict: undistort, IPPE per tag.

The offline path (``tagvio estimate`` on CSV corners) and the tests use this to run the
SAME estimator core as the live service. The detector's core (services/detector/core.py)
did not expose such a function when this was written, so it lives here; it follows the
detector's contract: OpenCV-convention pixels, corners in the C library's ``det->p`` order,
both IPPE solutions (cv2.solvePnPGeneric, SOLVEPNP_IPPE_SQUARE) best first.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.geometry import rot_to_quat
from tagvio.tagmap import TagMap, tag_corners_local
from tagvio.wire import header

F64 = NDArray[np.float64]


def ippe_square(corners_undist_px: F64, size: float, K: F64) -> list[dict[str, Any]]:
    """Both IPPE solutions T_CA of one square tag, best first.

    Args:
        corners_undist_px: (4, 2) undistorted pixels in the C library's corner order.
        size: tag edge (m).
        K: 3x3 intrinsics (the undistorted pixels are in this K, zero distortion).

    Returns:
        ``[{"p", "q", "reproj_err_px"}, ...]`` (1 or 2 entries), sorted by RMS error.
    """
    obj = tag_corners_local(size)
    img = np.ascontiguousarray(np.asarray(corners_undist_px, dtype=np.float64).reshape(4, 1, 2))
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    out = []
    for i in range(int(n)):
        R, _ = cv2.Rodrigues(rvecs[i])
        t = tvecs[i].reshape(3)
        # reprojection RMS recomputed here (cv2 reports it, but only for the refined set)
        pc = obj @ R.T + t
        proj = (pc[:, :2] / pc[:, 2:3]) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        err = float(np.sqrt(np.mean(np.sum((proj - img.reshape(4, 2)) ** 2, axis=1))))
        out.append(
            {"p": [float(v) for v in t], "q": [float(v) for v in rot_to_quat(R)], "reproj_err_px": err}
        )
    del errs
    out.sort(key=lambda d: d["reproj_err_px"])
    return out


def detections_from_corners(
    stamp_ns: int,
    tags: Iterable[tuple[int, Any]],
    camera: CameraModel,
    tag_map: TagMap,
    *,
    seq: int = 0,
    source: str = "estimate",
    family: str | None = None,
) -> dict[str, Any]:
    """A Detections/1 message from raw (distorted, OpenCV-convention) tag corners.

    Tags whose id is not in the map go to ``unknown_ids`` (they have no size, hence no pose).
    """
    msg = header("tagvio.Detections/1", stamp_ns=stamp_ns, seq=seq, source=source)
    out_tags: list[dict[str, Any]] = []
    unknown: list[int] = []
    for tid, corners in tags:
        tag = tag_map.get(int(tid))
        if tag is None:
            unknown.append(int(tid))
            continue
        raw = np.asarray(corners, dtype=np.float64).reshape(4, 2)
        und = camera.undistort_pixels(raw)
        poses = ippe_square(und, tag.size, camera.K)
        errs = [p["reproj_err_px"] for p in poses]
        ratio = errs[0] / errs[1] if len(errs) > 1 and errs[1] > 0 else 0.0
        out_tags.append(
            {
                "id": int(tid),
                "hamming": 0,
                "decision_margin": 0.0,
                "center_px": [float(v) for v in raw.mean(axis=0)],
                "corners_px": [[float(a), float(b)] for a, b in raw],
                "corners_undist_px": [[float(a), float(b)] for a, b in und],
                "size_m": float(tag.size),
                "poses": poses,
                "ambiguity_ratio": float(min(ratio, 1.0)),
            }
        )
    out_tags.sort(key=lambda t: t["id"])
    msg.update(
        camera=camera.name,
        family=family or tag_map.family,
        tags=out_tags,
        detector_ms=0.0,
        width=camera.width,
        height=camera.height,
        unknown_ids=unknown,
    )
    return msg


def make_assembler(tag_map: TagMap, camera: CameraModel, *, source: str = "estimate") -> Any:
    """``assemble(stamp_ns, tags, seq) -> Detections dict`` for raw corners.

    Uses the detector's own path (services.detector.core.DetectorCore.assemble: map filter,
    undistortion, IPPE + refinement) when it is importable, so offline re-estimation sees
    exactly what the live detector would publish; otherwise :func:`detections_from_corners`.
    """
    try:
        from services.detector.config import Config as DetectorConfig
        from services.detector.core import DetectorCore, RawDetections
    except ImportError:  # pragma: no cover - the detector ships with this repository
        DetectorCore = None

    if DetectorCore is None:
        return lambda stamp, tags, seq=0: detections_from_corners(
            stamp, tags, camera, tag_map, seq=seq, source=source
        )
    core = DetectorCore(DetectorConfig(family=tag_map.family), tag_map, camera, source=source)

    def assemble(stamp_ns: int, tags: list[tuple[int, Any]], seq: int = 0) -> dict[str, Any]:
        n = len(tags)
        corners = np.array([np.asarray(c, dtype=np.float64).reshape(4, 2) for _, c in tags]).reshape(n, 4, 2)
        raw = RawDetections(
            np.array([int(t) for t, _ in tags], dtype=np.int64),
            np.zeros(n, dtype=np.int64),
            np.zeros(n),
            corners.mean(axis=1) if n else np.zeros((0, 2)),
            corners,
        )
        msg = core.assemble(
            raw, width=camera.width, height=camera.height, stamp_ns=stamp_ns, seq=seq, camera_name=camera.name
        )
        msg["detector_ms"] = 0.0
        return msg

    return assemble
