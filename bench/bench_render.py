"""Synthetic camera speed: ms per 720x480 frame of the seed 737-tag map (goal <= 5 ms clean).

Cases measured side by side in one process: a clean frame at 1.0 and 1.7 m with each
distortion model, then each effect on its own (noise, vignetting + gain + shot noise,
rolling shutter, motion blur) and everything together; plus the renderer build (the first one
in a process, as a restarted camera service pays it, and the median of 5 more).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from tagvio.camera_model import CameraModel, load_camera
from tagvio.render import Effects, Renderer
from tagvio.tagmap import load_map

REPO = Path(__file__).resolve().parent.parent


def _median_ms(fn: Any, n: int) -> tuple[float, float]:
    """Median wall ms and median process CPU ms (all threads) of ``fn``."""
    fn()
    wall, cpu = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return float(np.median(wall)), float(np.median(cpu))


def _pose(h: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [2.41, 1.69, -h]
    return T


def run(quick: bool) -> dict[str, Any]:
    """Median ms per frame for each case."""
    n = 10 if quick else 40
    tag_map = load_map(REPO / "configs" / "maps" / "seed-737.yaml")
    cam = load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml")
    t0 = time.perf_counter()
    base = Renderer(tag_map, cam)
    first_s = time.perf_counter() - t0  # what a freshly started camera service pays
    builds = []
    for _ in range(5):
        t0 = time.perf_counter()
        Renderer(tag_map, cam)
        builds.append(time.perf_counter() - t0)
    fisheye = Renderer(
        tag_map,
        CameraModel.simple(720, 480, 420.0, dist=[0.05, -0.02, 0.01, -0.003], model="equidistant"),
    )
    v = np.array([0.8, 0.3, 0.0])
    w = np.array([0.2, -0.3, 0.5])
    cases: dict[str, tuple[Renderer, float, bool]] = {
        "clean plumb_bob 1.0 m": (base, 1.0, False),
        "clean plumb_bob 1.7 m": (base, 1.7, False),
        "clean equidistant 1.0 m": (fisheye, 1.0, False),
        "noise 2 DN": (base.with_effects(Effects(noise_sigma=2.0)), 1.0, False),
        "vignetting+gain+shot": (
            base.with_effects(Effects(vignetting=0.2, gain_jitter=0.03, shot_noise=0.2)),
            1.0,
            False,
        ),
        "rolling shutter 30 ms": (base.with_effects(Effects(rolling_shutter_s=0.03)), 1.0, True),
        "motion blur 8 ms": (base.with_effects(Effects(exposure_s=0.008)), 1.0, True),
        "all (scenario defaults + rs)": (
            base.with_effects(
                Effects(noise_sigma=2.0, vignetting=0.2, exposure_s=0.008, rolling_shutter_s=0.02)
            ),
            1.0,
            True,
        ),
    }
    out: dict[str, Any] = {
        "build_s": round(float(np.median(builds)), 4),
        "build_first_s": round(first_s, 4),
        "frame_ms": {},
        "frame_cpu_ms": {},
        "size": [720, 480],
        "goal_ms": 5.0,
    }
    for name, (r, h, moving) in cases.items():
        T = _pose(h)
        kw = {"v_W": v, "w_C": w} if moving else {}
        wall, cpu = _median_ms(lambda r=r, T=T, kw=kw: r.render(T, **kw), n)
        out["frame_ms"][name] = round(wall, 3)
        out["frame_cpu_ms"][name] = round(cpu, 3)
    blur = cases["motion blur 8 ms"][0]
    out["blur_subframes"] = blur._blur_samples(_pose(1.0), v, w)
    return out


def table(result: dict[str, Any]) -> list[str]:
    """Lines of the printed table."""
    lines = [
        f"renderer build (737 tags, 1 mm texels): {result['build_s'] * 1e3:.0f} ms median of 5"
        f" ({result.get('build_first_s', result['build_s']) * 1e3:.0f} ms the first in a process)",
        "case | wall ms/frame (720x480) | CPU ms (all threads)",
    ]
    for name, ms in result["frame_ms"].items():
        lines.append(f"{name} | {ms:.2f} | {result['frame_cpu_ms'][name]:.2f}")
    lines.append(
        f"motion blur sub-frames at 0.8 m/s, 1 m: {result['blur_subframes']}; goal {result['goal_ms']} ms"
    )
    return lines
