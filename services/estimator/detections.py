"""Raw corners -> a ``tagvio.Detections/1`` dict: map filter, undistortion, both poses per tag.

The offline path (``tagvio estimate`` on CSV corners), the synthetic detections and the
tests use this to run the SAME estimator core as the live service, on the same poses the
live detector publishes: undistortion and the refined IPPE pair come from
:mod:`tagvio.tagpose`, as in the detector. Pixels are OpenCV-convention, corners in the C
library's ``det->p`` order.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.tagmap import TagMap
from tagvio.tagpose import tag_poses, undistort_corners
from tagvio.wire import header

F64 = NDArray[np.float64]


def detections_from_corners(
    stamp_ns: int,
    tags: Iterable[tuple[int, Any]],
    camera: CameraModel,
    tag_map: TagMap,
    *,
    seq: int = 0,
    source: str = "estimate",
    family: str | None = None,
    refine_iters: int = 1,
) -> dict[str, Any]:
    """A Detections/1 message from raw (distorted, OpenCV-convention) tag corners.

    Tags whose id is not in the map go to ``unknown_ids`` (they have no size, hence no pose);
    ``refine_iters`` as the detector's config (its default, 1).
    """
    msg = header("tagvio.Detections/1", stamp_ns=stamp_ns, seq=seq, source=source)
    out_tags: list[dict[str, Any]] = []
    unknown: list[int] = []
    ids: list[int] = []
    sizes: list[float] = []
    raws: list[F64] = []
    for tid, corners in tags:
        tag = tag_map.get(int(tid))
        if tag is None:
            unknown.append(int(tid))
            continue
        ids.append(int(tid))
        sizes.append(float(tag.size))
        raws.append(np.asarray(corners, dtype=np.float64).reshape(4, 2))
    fam = family or tag_map.family
    if ids:
        raw = np.array(raws)
        xn, und, bad = undistort_corners(camera, raw)
        res = tag_poses(xn, und, np.array(sizes), ~bad, camera.K, refine_iters=refine_iters)
        for k, tid in enumerate(ids):
            entry: dict[str, Any] = {
                "id": tid,
                "hamming": 0,
                "decision_margin": 0.0,
                "center_px": [float(v) for v in raw[k].mean(axis=0)],
                "corners_px": raw[k].tolist(),
                "corners_undist_px": und[k].tolist(),
                "family": fam,
                "size_m": sizes[k],
            }
            pose = res.poses[k]
            if pose is not None:
                entry["poses"], entry["ambiguity_ratio"] = pose
            out_tags.append(entry)
    out_tags.sort(key=lambda t: t["id"])
    msg.update(
        camera=camera.name,
        family=fam,
        tags=out_tags,
        detector_ms=0.0,
        width=camera.width,
        height=camera.height,
        unknown_ids=sorted(unknown),
    )
    return msg


def make_assembler(tag_map: TagMap, camera: CameraModel, *, source: str = "estimate") -> Any:
    """``assemble(stamp_ns, tags, seq) -> Detections dict`` for raw corners of one map and camera."""

    def assemble(stamp_ns: int, tags: list[tuple[int, Any]], seq: int = 0) -> dict[str, Any]:
        return detections_from_corners(stamp_ns, tags, camera, tag_map, seq=seq, source=source)

    return assemble
