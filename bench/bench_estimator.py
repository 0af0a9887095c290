"""Estimator time per frame with 5, 30 and 100 tags, every method side by side.

Frames: synthetic views of the seed-737 map (services/estimator/synth.py) from 2 m with a
wide camera, 0.3 px corner noise, subsampled to exactly N tags. Each method runs over the
same frames; the figure is the median of the estimator's own ``compute_ms`` (wall clock,
inside ``update``; message parsing included, Zenoh excluded). The machine is shared: the
ratios measured together are the figures to quote. Goal: multitag <= 1 ms median at 30.
"""

from __future__ import annotations

import time

import numpy as np

from services.estimator.factory import make_estimator
from services.estimator.synth import make_frame
from tagvio.camera_model import CameraModel
from tagvio.geometry import rot_to_quat
from tagvio.tagmap import load_map
from tagvio.vehicle import load_vehicle

METHODS = ("jbo", "two-size", "iqr", "euc", "mean", "iqr+fir", "multitag")
SIZES = (5, 30, 100)


def _reference_op_us() -> float:
    """CPU microseconds of one small numpy op (120x3 @ 3x3 + t): how loaded/slow the machine is.

    About 1-2 us on an idle modern core; divide a method's CPU figure by it to compare runs.
    """
    X = np.random.default_rng(0).random((120, 3))
    R, t = np.eye(3), np.ones(3)
    c0 = time.process_time()
    for _ in range(5000):
        X @ R.T + t
    return round((time.process_time() - c0) / 5000 * 1e6, 2)


def run(
    quick: bool = False, sizes: tuple[int, ...] = SIZES, count: int | None = None
) -> dict[str, dict[str, float]]:
    """``{method: {"5": us, "30": us, "100": us}}`` medians per frame (wall, microseconds).

    ``sizes`` and ``count`` (frames per size) shrink it for the smoke test.

    ``cpu:<method>`` entries hold the same medians in process CPU time: on a shared,
    overloaded machine the wall figure includes time the process was not running.
    ``reference_op`` is the CPU time of one small numpy op measured beside them.
    """
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    tag_map = load_map(repo / "configs/maps/seed-737.yaml")
    cam = CameraModel.simple(1280, 960, 500)
    T_BC = load_vehicle("qr01").T_BC
    rng = np.random.default_rng(11)
    count = count or (10 if quick else 40)
    reps = 1 if quick else 3
    out: dict[str, dict[str, float]] = {m: {} for m in METHODS}
    for n in sizes:
        frames = []
        while len(frames) < count:
            f = make_frame(
                rng,
                tag_map,
                cam,
                T_BC,
                stamp_ns=10**18 + len(frames) * 10**9,
                noise_px=0.3,
                alt=(1.9, 2.2),
                tilt_deg=10.0,
                max_tags=n,
            )
            if len(f.det["tags"]) == n:
                frames.append(f)
        ekf = [  # what an Odometry message carries (the estimator's motion prior)
            {
                "stamp_ns": f.det["stamp_ns"],
                "p": f.T_WB[:3, 3].tolist(),
                "q": rot_to_quat(f.T_WB[:3, :3]).tolist(),
            }
            for f in frames
        ]
        out.setdefault("reference_op", {})[str(n)] = _reference_op_us()
        for m in METHODS:
            est = make_estimator(m, tag_map, T_BC, cam)
            ms, cpu = [], []
            for _ in range(reps):
                for f, e in zip(frames, ekf, strict=True):
                    c0 = time.process_time()
                    ms.append(est.update(f.det, e)["compute_ms"])
                    cpu.append(time.process_time() - c0)
            out[m][str(n)] = round(float(np.median(ms)) * 1e3, 1)
            out.setdefault(f"cpu:{m}", {})[str(n)] = round(float(np.median(cpu)) * 1e6, 1)
    return out


def table(res: dict[str, dict[str, float]]) -> list[str]:
    """Markdown table: method x tags -> median microseconds per frame."""
    lines = ["| method | 5 tags (us) | 30 tags (us) | 100 tags (us) |", "|---|---:|---:|---:|"]
    for m, row in res.items():
        fmt = ".2f" if m == "reference_op" else ".0f"
        cells = " | ".join(format(row.get(k, float("nan")), fmt) for k in ("5", "30", "100"))
        lines.append(f"| {m} | {cells} |")
    lines.append(f"(goal: multitag <= 1000 us at 30 tags; {time.strftime('%H:%M UTC', time.gmtime())})")
    return lines
