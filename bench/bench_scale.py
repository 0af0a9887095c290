"""Scale: a 10,000-tag map (load, memory, per-frame lookups) and 100 tags in view.

The map: 100 x 100 tagStandard52h13 tags (tagStandard41h12 has only 2115 codes, so a
10,000-tag floor needs a larger family), ids 0..9999 row-major, 0.25 m pitch over a
25 x 25 m floor, sizes cycling 0.20 / 0.15 / 0.10 / 0.08 m, written in the native format by
``tagvio.tagmap.save_map`` and read back by ``load_map`` (the seed-737 map alongside).
Memory: tracemalloc peak and retained while loading, and the process RSS delta.

100 tags in view: synthetic frames (services/estimator/synth.py, 0.3 px corner noise) of
that map from 3.2-3.6 m with the qr01 720x480 camera, subsampled to exactly 100 tags.
The detector-to-VisionPose path per frame, each stage median: the detector core's
``assemble`` (map filter, undistortion, both IPPE poses refined, the Detections dict)
on the library-style detections of those corners, Detections encode + decode (the wire),
the estimator (``multitag`` and ``iqr+fir``), VisionPose encode. No image: the library's
own detection time scales with pixels, not with the map (see bench_detector).
"""

from __future__ import annotations

import gc
import os
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
N_SIDE = 100
PITCH_M = 0.25
SIZES_M = (0.20, 0.15, 0.10, 0.08)
FAMILY = "tagStandard52h13"


def make_map() -> Any:
    """The 10,000-tag TagMap (see the module doc)."""
    from tagvio.geometry import transform_from_pq
    from tagvio.tagmap import Tag, build_map

    tags = []
    for j in range(N_SIDE):
        for i in range(N_SIDE):
            k = j * N_SIDE + i
            p = [0.125 + i * PITCH_M, 0.125 + j * PITCH_M, 0.0]
            tags.append(
                Tag(id=k, size=SIZES_M[(i + j) % len(SIZES_M)], T_WA=transform_from_pq(p, [1, 0, 0, 0]))
            )
    return build_map(tags, family=FAMILY, source=f"bench_scale {N_SIDE * N_SIDE} tags")


def _clock() -> float:
    """Thread CPU seconds: stage costs that a loaded, shared machine does not inflate."""
    return time.thread_time()


def _rss_mb() -> float:
    import psutil

    return float(psutil.Process(os.getpid()).memory_info().rss) / 2**20


def _median_us(fn: Any, n: int) -> float:
    t = []
    for _ in range(n):
        t0 = _clock()
        fn()
        t.append(_clock() - t0)
    return float(np.median(t) * 1e6)


def load_figures(path: Path, reps: int) -> dict[str, Any]:
    """Load time (median of ``reps``), tracemalloc peak/retained and RSS delta of one load."""
    from tagvio.tagmap import load_map

    times = []
    for _ in range(reps):
        gc.collect()
        t0 = _clock()
        m = load_map(path)
        times.append(_clock() - t0)
        del m
    gc.collect()
    rss0 = _rss_mb()
    tracemalloc.start()
    m = load_map(path)
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = _rss_mb()
    return {
        "tags": len(m),
        "file_kb": path.stat().st_size / 1024,
        "load_s_p50": float(np.median(times)),
        "retained_mb": cur / 2**20,
        "peak_mb": peak / 2**20,
        "rss_delta_mb": rss1 - rss0,
        "map": m,
    }


def lookup_figures(tag_map: Any, n_ids: int, reps: int) -> dict[str, float]:
    """Per-frame map work for ``n_ids`` detected ids: get(), corners_world() for each."""
    rng = np.random.default_rng(1)
    ids = [*rng.choice(tag_map.ids(), size=n_ids, replace=False).tolist(), 10**6, 10**6 + 1]  # 2 unknown
    return {
        "ids": n_ids,
        "get_us": _median_us(lambda: [tag_map.get(i) for i in ids], reps),
        "corners_world_us": _median_us(lambda: [tag_map.get(i).corners_world() for i in ids[:n_ids]], reps),
    }


def _view_frames(tag_map: Any, cam: Any, T_BC: Any, n_frames: int, n_tags: int) -> list[Any]:
    """Up to ``n_frames`` synthetic frames over the map with exactly ``n_tags`` tags in view."""
    from services.estimator.synth import make_frame
    from tagvio.geometry import transform

    rng = np.random.default_rng(7)
    frames = []
    tries = 0
    while len(frames) < n_frames and tries < 50 * n_frames:
        tries += 1
        p = [rng.uniform(5.0, 20.0), rng.uniform(5.0, 20.0), -rng.uniform(3.2, 3.6)]
        yaw = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        f = make_frame(
            rng,
            tag_map,
            cam,
            T_BC,
            stamp_ns=10**18 + len(frames) * 10**8,
            T_WC=transform(R, p),
            max_tags=n_tags,
        )
        if len(f.det["tags"]) == n_tags:
            frames.append(f)
    return frames


def _raw_detections(tags: list[dict[str, Any]]) -> Any:
    """The library's RawDetections that would have given these Detections tags."""
    from services.detector.core import RawDetections

    corners = np.array([tg["corners_px"] for tg in tags], dtype=np.float64)
    return RawDetections(
        np.array([tg["id"] for tg in tags], dtype=np.int64),
        np.zeros(len(tags), dtype=np.int64),
        np.full(len(tags), 80.0),
        corners.mean(axis=1),
        corners,
    )


def _time_frame(
    core: Any, ests: dict[str, Any], f: Any, cam: Any, t: dict[str, list[float]]
) -> tuple[int, int]:
    """Time each stage of one frame into ``t``: (Detections bytes, 1 if multitag gave a pose)."""
    from tagvio import wire

    raw = _raw_detections(f.det["tags"])
    t0 = _clock()
    det = core.assemble(raw, width=cam.width, height=cam.height, stamp_ns=f.det["stamp_ns"])
    t1 = _clock()
    data = wire.encode(det)
    t2 = _clock()
    msg = wire.decode(data, "tagvio.Detections/1")
    t3 = _clock()
    t["assemble"].append(t1 - t0)
    t["det_encode"].append(t2 - t1)
    t["det_decode"].append(t3 - t2)
    valid = 0
    for m, est in ests.items():
        t4 = _clock()
        out = est.update(msg, None)
        t5 = _clock()
        t[f"estimate:{m}"].append(t5 - t4)
        if m == "multitag":
            out["seq"], out["source"] = 1, "bench"
            t6 = _clock()
            wire.encode(out)
            t["vo_encode"].append(_clock() - t6)
            valid = int(out["valid"])
    return len(data), valid


def view_figures(tag_map: Any, n_frames: int, n_tags: int) -> dict[str, Any]:
    """The detector-to-VisionPose path with ``n_tags`` in view (stage medians, microseconds)."""
    from services.detector.config import Config
    from services.detector.core import DetectorCore
    from services.estimator.factory import make_estimator
    from tagvio.camera_model import load_camera
    from tagvio.vehicle import load_vehicle

    cam = load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml")
    T_BC = load_vehicle("qr01").T_BC
    frames = _view_frames(tag_map, cam, T_BC, n_frames, n_tags)
    if not frames:
        return {"tags": n_tags, "frames": 0}
    # the core's library detector is never called here; a small family keeps its set-up cheap
    core = DetectorCore(Config(family="tag16h5"), tag_map, cam)
    ests = {m: make_estimator(m, tag_map, T_BC, cam) for m in ("multitag", "iqr+fir")}
    t: dict[str, list[float]] = {k: [] for k in ("assemble", "det_encode", "det_decode", "vo_encode")}
    t.update({f"estimate:{m}": [] for m in ests})
    n_out = 0
    n_bytes = 0
    try:
        for _rep in range(3):
            for f in frames:
                n_bytes, valid = _time_frame(core, ests, f, cam, t)
                n_out += valid
    finally:
        core.close()
    med = {k: float(np.median(v) * 1e6) for k, v in t.items()}
    path = (
        med["assemble"] + med["det_encode"] + med["det_decode"] + med["estimate:multitag"] + med["vo_encode"]
    )
    return {
        "tags": n_tags,
        "frames": len(frames),
        "valid_pose_frac": n_out / (3 * len(frames)),
        "detections_bytes": n_bytes,
        "us_p50": med,
        "path_us_p50": path,
    }


def run(quick: bool) -> dict[str, Any]:
    """Scale figures: the 10k map vs seed-737, lookups, 100 (and 30) tags in view."""
    from tagvio.tagmap import save_map

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="tagvio-scale-") as tmp:
        path = Path(tmp) / "map10k.yaml"
        t0 = _clock()
        big = make_map()
        t1 = _clock()
        save_map(big, path)
        t2 = _clock()
        del big
        out["build_s"] = t1 - t0
        out["save_s"] = t2 - t1
        ten = load_figures(path, 1)
        seed = load_figures(REPO / "configs" / "maps" / "seed-737.yaml", 1 if quick else 3)
    tag_map = ten.pop("map")
    seed_map = seed.pop("map")
    out["map10k"] = ten
    out["seed737"] = seed
    n = 300 if quick else 2000
    out["lookup10k"] = lookup_figures(tag_map, 100, n)
    out["lookup737"] = lookup_figures(seed_map, 100, n)
    nf = 4 if quick else 12
    out["view100"] = view_figures(tag_map, nf, 100)
    out["view30"] = view_figures(tag_map, nf, 30)
    return out


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    lines = [
        "| map | tags | file kB | load s | retained MB | peak MB | RSS delta MB | 100 get() us | 100 corners us |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, lk in (("map10k", "lookup10k"), ("seed737", "lookup737")):
        m, lu = r[name], r[lk]
        lines.append(
            f"| {name} | {m['tags']} | {m['file_kb']:.0f} | {m['load_s_p50']:.3f} | {m['retained_mb']:.1f} | "
            f"{m['peak_mb']:.1f} | {m['rss_delta_mb']:.1f} | {lu['get_us']:.1f} | {lu['corners_world_us']:.0f} |"
        )
    lines.append(f"10k map: build {r['build_s']:.2f} s, save {r['save_s']:.2f} s")
    lines += [
        "",
        "detector-to-VisionPose path on the 10k map (medians, us per frame):",
        "| tags | assemble | Detections encode | decode | multitag | iqr+fir | VisionPose encode | path (multitag) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k in ("view30", "view100"):
        v = r[k]
        if not v.get("frames"):
            lines.append(f"| {v['tags']} | (no frame with that many tags) |||||||")
            continue
        u = v["us_p50"]
        lines.append(
            f"| {v['tags']} | {u['assemble']:.0f} | {u['det_encode']:.0f} | {u['det_decode']:.0f} | "
            f"{u['estimate:multitag']:.0f} | {u['estimate:iqr+fir']:.0f} | {u['vo_encode']:.0f} | {v['path_us_p50']:.0f} |"
        )
    return lines


if __name__ == "__main__":
    from bench import script_main

    script_main(run, table)
