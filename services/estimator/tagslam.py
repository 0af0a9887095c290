"""Import a TagSLAM test recording (berndpfrommer/tagslam_test layout) into tagvio files.

A test folder holds ``cameras.yaml`` (Kalibr: intrinsics [fx, fy, cx, cy], distortion
``radtan`` (k1 k2 p1 p2 [k3]) or ``equidistant`` (k1..k4), resolution), ``tagslam.yaml``
(bodies, tag sizes, prior poses as axis-angle), ``tf_static_final.csv`` (TagSLAM's optimised
map -> body -> tag_i and rig -> cam0 transforms, quaternions x, y, z, w), ``detections.csv``
(stamp_ns, topic, tag_id, family, hamming, c0x..c3y, cx, cy) and the reference trajectory
``tf_timeseries.csv`` / ``odom.csv`` (map -> rig per frame).

Conventions (see tests/data/tagslam/PROVENANCE.md): TagSLAM's tag frame S has corners
c0..c3 = (-s/2,-s/2), (s/2,-s/2), (s/2,s/2), (-s/2,s/2), z = 0 (x right, y up, z out of
the tag). tagvio's tag frame A (x right, y down, z into the tag) lists the C library's
corners (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2): the same physical corners in the
same order when R_SA = diag(1, -1, -1) (180 deg about x). So T_WA = T_W,S · diag(1, -1, -1)
and Tag.corners_world() reproduces c0..c3. The detections' corners c0..c3 are the image
points of those corners; pixel coordinates are used as they are (projecting the map with
the reference reproduces them to ~0.1 px, so no half-pixel shift is needed).

The reference camera pose is T_map_cam0 = T_map_rig · T_rig_cam0.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel, save_camera
from tagvio.errors import CameraError, MapError
from tagvio.geometry import exp_so3, pq_from_transform, transform, transform_from_pq
from tagvio.tagmap import Tag, TagMap, build_map, save_map

F64 = NDArray[np.float64]
R_SA = np.diag([1.0, -1.0, -1.0])
FAMILY = "tag36h11"


def _T_xyzw(tx: float, ty: float, tz: float, qx: float, qy: float, qz: float, qw: float) -> F64:
    return transform_from_pq([tx, ty, tz], [qw, qx, qy, qz])


def _axis_angle_T(pose: dict[str, Any]) -> F64:
    p = pose.get("position", {})
    r = pose.get("rotation", {})
    return transform(exp_so3([float(r.get(k, 0.0)) for k in "xyz"]), [float(p.get(k, 0.0)) for k in "xyz"])


def load_camera(folder: Path) -> CameraModel:
    """cam0 of ``cameras.yaml`` (Kalibr) as a CameraModel."""
    path = folder / "cameras.yaml"
    try:
        doc = yaml.safe_load(path.read_text())
        cam = doc["cam0"]
        fx, fy, cx, cy = (float(v) for v in cam["intrinsics"])
        w, h = (int(v) for v in cam["resolution"])
        model = {"radtan": "plumb_bob", "equidistant": "equidistant"}[cam.get("distortion_model", "radtan")]
        D = [float(v) for v in cam.get("distortion_coeffs", [])]
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as err:
        raise CameraError(f"{path}: not a Kalibr cameras.yaml with cam0: {err}") from err
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return CameraModel(width=w, height=h, K=K, D=np.array(D), model=model, name="cam0")  # type: ignore[arg-type]


def _static(folder: Path) -> dict[tuple[str, str], F64]:
    out: dict[tuple[str, str], F64] = {}
    path = folder / "tf_static_final.csv"
    with path.open() as f:
        for row in csv.DictReader(f):
            vals = [float(row[k]) for k in ("tx", "ty", "tz", "qx", "qy", "qz", "qw")]
            out[(row["parent"], row["child"])] = _T_xyzw(*vals)
    return out


def _sizes(folder: Path) -> tuple[dict[int, float], float | None, dict[int, F64]]:
    """Tag sizes by id, the default size, and prior tag poses in their body (axis-angle)."""
    doc = yaml.safe_load((folder / "tagslam.yaml").read_text())
    sizes: dict[int, float] = {}
    priors: dict[int, F64] = {}
    default = None
    for entry in doc.get("bodies", []):
        for name, body in entry.items():
            if not isinstance(body, dict):
                continue
            if body.get("default_tag_size") is not None and name == doc.get("default_body"):
                default = float(body["default_tag_size"])
            T_body = _axis_angle_T(body.get("pose", {})) if body.get("pose") else np.eye(4)
            for tag in body.get("tags", []) or []:
                sizes[int(tag["id"])] = float(tag.get("size", body.get("default_tag_size")))
                if tag.get("pose"):
                    priors[int(tag["id"])] = T_body @ _axis_angle_T(tag["pose"])
    return sizes, default, priors


def load_map(folder: Path) -> TagMap:
    """The tag map: TagSLAM's optimised tag poses (tf_static_final.csv), tagvio tag frames.

    Falls back to the prior poses of tagslam.yaml for tags tf_static_final.csv lacks.
    """
    sizes, default, priors = _sizes(folder)
    static = _static(folder)
    body_in_map = {child: T for (parent, child), T in static.items() if parent == "map"}
    tags: dict[int, Tag] = {}
    for (parent, child), T in static.items():
        if not child.startswith("tag_"):
            continue
        tid = int(child[4:])
        T_map_body = body_in_map.get(parent, np.eye(4)) if parent != "map" else np.eye(4)
        size = sizes.get(tid, default)
        if size is None:
            raise MapError(f"{folder}: no size for tag {tid}")
        T_WS = T_map_body @ T
        T_WA = T_WS.copy()
        T_WA[:3, :3] = T_WS[:3, :3] @ R_SA
        tags[tid] = Tag(id=tid, size=size, T_WA=T_WA)
    for tid, T_WS in priors.items():
        if tid not in tags:
            T_WA = T_WS.copy()
            T_WA[:3, :3] = T_WS[:3, :3] @ R_SA
            tags[tid] = Tag(id=tid, size=sizes.get(tid, default or 0.0), T_WA=T_WA)
    return build_map(tags.values(), family=FAMILY, frame="local_frd", source=str(folder))


def load_detections(folder: Path) -> list[tuple[int, list[tuple[int, F64]]]]:
    """Frames [(stamp_ns, [(id, corners (4, 2))...])...] in time order."""
    frames: dict[int, list[tuple[int, F64]]] = defaultdict(list)
    with (folder / "detections.csv").open() as f:
        for row in csv.DictReader(f):
            c = np.array([float(row[f"c{k}{a}"]) for k in range(4) for a in "xy"]).reshape(4, 2)
            frames[int(row["stamp_ns"])].append((int(row["tag_id"]), c))
    return sorted(frames.items())


def load_reference(folder: Path) -> dict[int, F64]:
    """Reference camera poses T_map_cam0 by stamp (tf_timeseries.csv, else odom.csv)."""
    static = _static(folder)
    T_rig_cam = next((T for (p, c), T in static.items() if c == "cam0"), np.eye(4))
    out: dict[int, F64] = {}
    path = folder / "tf_timeseries.csv"
    if not path.exists():
        path = folder / "odom.csv"
    with path.open() as f:
        for row in csv.DictReader(f):
            vals = [float(row[k]) for k in ("tx", "ty", "tz", "qx", "qy", "qz", "qw")]
            out[int(row["stamp_ns"])] = _T_xyzw(*vals) @ T_rig_cam
    return out


def import_folder(folder: Path, out: Path) -> dict[str, Path]:
    """Write map.yaml, camera.yaml, detections.csv (tagvio layout) and reference.csv into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        k: out / n
        for k, n in (
            ("map", "map.yaml"),
            ("camera", "camera.yaml"),
            ("detections", "detections.csv"),
            ("reference", "reference.csv"),
        )
    }
    save_map(load_map(folder), paths["map"])
    save_camera(load_camera(folder), paths["camera"])
    with paths["detections"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stamp_ns", "tag_id", "c0x", "c0y", "c1x", "c1y", "c2x", "c2y", "c3x", "c3y"])
        for stamp, tags in load_detections(folder):
            for tid, c in tags:
                w.writerow([stamp, tid, *[repr(float(v)) for v in c.reshape(-1)]])
    with paths["reference"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stamp_ns", "x", "y", "z", "qw", "qx", "qy", "qz"])
        for stamp, T in sorted(load_reference(folder).items()):
            p, q = pq_from_transform(T)
            w.writerow([stamp, *[repr(float(v)) for v in (*p, *q)]])
    return paths


def main(argv: list[str]) -> int:
    """``tagvio estimate import-tagslam FOLDER OUT``."""
    ap = argparse.ArgumentParser(prog="tagvio estimate import-tagslam", description=__doc__.split("\n")[0])
    ap.add_argument("folder", help="a tagslam_test test folder (cameras.yaml, tagslam.yaml, ...)")
    ap.add_argument("out", help="output folder for map.yaml, camera.yaml, detections.csv, reference.csv")
    a = ap.parse_args(argv)
    try:
        paths = import_folder(Path(a.folder), Path(a.out))
    except (OSError, KeyError, ValueError, MapError, CameraError, yaml.YAMLError) as err:
        print(f"tagvio estimate import-tagslam: {err}", file=sys.stderr)
        return 1
    for k, p in paths.items():
        print(f"{k}: {p}")
    return 0
