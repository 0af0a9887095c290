"""AprilTag's corner bias on rendered views of the seed map, per tag size in pixels.

Why: a bundle adjustment (``tagvio map refine``) takes its metric scale from the tag sizes,
so a detector that puts corners outward (tags seen too large) shrinks the refined map by
about 1.4 b / s for tags seen at s px (configs/maps/README.md, "Not met"). Views: the seed
737-tag map, 720 x 480 px, f 600 px, the laid-map scenario's camera effects (noise, shot
noise, vignetting, gain jitter; no motion), camera straight down at 0.3, 0.5, 0.8 or 1.0 m,
yaw 180 deg (the square's: tag edges along the pixel grid) or uniform; the detector core at
quad_decimate 2 (the lockstep flight's). Per detection, against the projected truth: the
radial offset (the mean over its 4 corners of the offset along the tag's diagonal, outward
> 0) and the common offset (mean over the corners, u and v).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
BINS = ((10, 20), (20, 30), (30, 45), (45, 70), (70, 100), (100, 250))


def _offsets(yaw_grid: bool, n: int, seed: int) -> list[tuple[float, float, float, float]]:
    """(edge px, radial px, du px, dv px) of every tag detected in ``n`` views."""
    from services.detector.config import Config
    from services.detector.core import DetectorCore
    from tagvio.camera_model import CameraModel
    from tagvio.config import load_config
    from tagvio.geometry import exp_so3, transform
    from tagvio.render import Effects, Renderer
    from tagvio.tagmap import load_map

    tag_map = load_map(REPO / "configs" / "maps" / "seed-737.yaml")
    cam = CameraModel.simple(720, 480, 600.0)
    fx = Effects(noise_sigma=2.0, vignetting=0.2, shot_noise=0.05, gain_jitter=0.02)
    renderer = Renderer(tag_map, cam, fx, seed=seed)
    det = DetectorCore(load_config(Config, None, overrides={"quad_decimate": 2.0}), tag_map, cam)
    rng = np.random.default_rng(seed)
    lo, hi = tag_map.extent()
    rows = []
    for i in range(n):
        yaw = math.pi if yaw_grid else rng.uniform(0.0, 2 * math.pi)
        xy = rng.uniform(lo[:2] + 0.5, hi[:2] - 0.5)
        T_WC = transform(exp_so3([0.0, 0.0, yaw]), [xy[0], xy[1], -rng.choice([0.3, 0.5, 0.8, 1.0])])
        truth = renderer.visible_corners(T_WC, margin_px=3)
        for t in det.detect(renderer.render(T_WC), stamp_ns=i)["tags"]:
            if t["id"] in truth:
                p = truth[t["id"]]
                out = (p - p.mean(axis=0)) / np.linalg.norm(p - p.mean(axis=0), axis=1, keepdims=True)
                e = np.asarray(t["corners_px"], dtype=np.float64).reshape(4, 2) - p
                rows.append(
                    (float(np.linalg.norm(p[1] - p[0])), float((e * out).sum(axis=1).mean()), *e.mean(axis=0))
                )
    return rows


def _binned(rows: list[tuple[float, float, float, float]]) -> list[dict[str, Any]]:
    A = np.array(rows).reshape(-1, 4)
    out = []
    for lo, hi in BINS:
        B = A[(A[:, 0] >= lo) & (A[:, 0] < hi)]
        if len(B) >= 5:
            out.append(
                {
                    "edge_px": [lo, hi],
                    "n": len(B),
                    "radial_px": round(float(B[:, 1].mean()), 5),
                    "radial_sem_px": round(float(B[:, 1].std() / math.sqrt(len(B))), 5),
                    "common_px": [round(float(B[:, 2].mean()), 4), round(float(B[:, 3].mean()), 4)],
                }
            )
    return out


def run(quick: bool) -> dict[str, Any]:
    """Radial and common corner offsets per tag-size bin, grid-aligned and random yaw."""
    n = 40 if quick else 300
    return {
        "views": n,
        "yaw_180": _binned(_offsets(True, n, 5)),
        "yaw_random": _binned(_offsets(False, n, 6)),
    }


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    lines = [
        f"AprilTag corner offsets against the projected truth, {r['views']} views per yaw (seed map, 0.3-1.0 m)",
        "| yaw | tag edge px | detections | radial px (outward > 0) | common du, dv px |",
    ]
    for name in ("yaw_180", "yaw_random"):
        for b in r[name]:
            lines.append(
                f"| {name[4:]} | {b['edge_px'][0]}-{b['edge_px'][1]} | {b['n']} | "
                f"{b['radial_px']:+.4f} +- {b['radial_sem_px']:.4f} | {b['common_px'][0]:+.3f}, {b['common_px'][1]:+.3f} |"
            )
    return lines
