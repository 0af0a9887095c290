"""``tagvio detect IMAGE... [--family F] [--camera CAM] [--map MAP] [--tag-size S] --json``.

Prints, per image, the tags found (OpenCV pixel convention: the centre of the top-left
pixel is (0, 0); the AprilTag C library's own output is 0.5 px larger)::

    [{"image": "a.jpg", "width": 799, "height": 533, "unknown_ids": [],
      "detections": [{"id": 0, "family": "tag36h11", "hamming": 0, "decision_margin": 90.1,
                      "center": [x, y], "corners": [[x, y], ...4, the C library's det->p order],
                      "corners_undist": [...]  (with --camera),
                      "size_m": 0.065, "pose": {"p", "q", "reproj_err_px"}, "pose_alt": {...},
                      "ambiguity_ratio": 0.05}  (pose* when a camera and a size are known)]}]

Sizes come from the map (``--map``; ids not in it are dropped and listed in
``unknown_ids``) or ``--tag-size`` for every id. A missing or unreadable image is one
error line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.detector.config import load
from services.detector.core import DetectorCore
from tagvio.camera_model import load_camera
from tagvio.config import parse_overrides
from tagvio.errors import TagvioError
from tagvio.tagfamily import FAMILIES
from tagvio.tagmap import load_map


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="tagvio detect", description="Detect AprilTags in images and print them as JSON."
    )
    ap.add_argument("images", nargs="+", metavar="IMAGE", help="image files (any format OpenCV reads)")
    ap.add_argument(
        "--family", choices=FAMILIES, help="tag family (default: the map's, else tagStandard41h12)"
    )
    ap.add_argument("--camera", help="camera calibration (ROS camera_info YAML): undistortion and poses")
    ap.add_argument("--map", help="tag map: sizes per id; ids not in it are dropped")
    ap.add_argument("--tag-size", type=float, help="tag size in m (black border edge) for every id")
    ap.add_argument("--config", help="detector config file (services/detector/README.md)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. quad_decimate=1",
    )
    ap.add_argument(
        "--json", action="store_true", help="print JSON (the only output format; kept for scripts)"
    )
    return ap


def _pose(p: dict[str, Any]) -> dict[str, Any]:
    return {"p": p["p"], "q": p["q"], "reproj_err_px": p["reproj_err_px"]}


def detections_json(msg: dict[str, Any]) -> list[dict[str, Any]]:
    """The CLI's per-tag records of one Detections message."""
    out = []
    for t in msg["tags"]:
        rec: dict[str, Any] = {
            "id": t["id"],
            "family": t["family"],
            "hamming": t["hamming"],
            "decision_margin": t["decision_margin"],
            "center": t["center_px"],
            "corners": t["corners_px"],
        }
        if t["corners_undist_px"] != t["corners_px"]:
            rec["corners_undist"] = t["corners_undist_px"]
        if "size_m" in t:
            rec["size_m"] = t["size_m"]
        if "poses" in t:
            rec["pose"] = _pose(t["poses"][0])
            rec["pose_alt"] = _pose(t["poses"][1])
            rec["ambiguity_ratio"] = t["ambiguity_ratio"]
        out.append(rec)
    return out


def read_gray(path: str) -> np.ndarray:
    """A grey uint8 image; TagvioError with the path if it is missing or not an image."""
    p = Path(path)
    if not p.is_file():
        raise TagvioError(f"{path}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise TagvioError(f"{path}: not an image OpenCV can read")
    return img


def main(argv: list[str]) -> int:
    """Run the command; 0 on success, 1 on bad input (one line on stderr)."""
    a = _parser().parse_args(argv)
    try:
        overrides = parse_overrides(a.set)
        if a.family:
            overrides["family"] = a.family
        if a.tag_size is not None:
            overrides["tag_size"] = a.tag_size
        cfg = load(a.config, overrides)
        tag_map = load_map(a.map) if a.map else None
        camera = load_camera(a.camera) if a.camera else None
        core = DetectorCore(cfg, tag_map, camera, source="tagvio-detect")
        results = []
        for i, path in enumerate(a.images):
            img = read_gray(path)
            before = core.stats.camera_size_mismatch
            msg = core.detect(img, stamp_ns=0, seq=i, camera_name=camera.name if camera else "camera")
            if core.stats.camera_size_mismatch > before and camera is not None:
                print(
                    f"tagvio detect: {path}: image {msg['width']}x{msg['height']} but camera "
                    f"{camera.width}x{camera.height}: no undistortion, no poses",
                    file=sys.stderr,
                )
            results.append(
                {
                    "image": path,
                    "width": msg["width"],
                    "height": msg["height"],
                    "detections": detections_json(msg),
                    "unknown_ids": msg["unknown_ids"],
                }
            )
    except TagvioError as err:
        print(f"tagvio detect: {err}", file=sys.stderr)
        return 1
    json.dump(results, sys.stdout, indent=1 if a.json else None)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
