"""``tagvio map refine`` on a 5-minute recording of the seed 737-tag map (goal: under a minute).

The recording: 6000 frames at 20 Hz (5 min; ``--quick``: 1200, 1 min) along a lawnmower
path over the whole map at 0.8-1.2 m with a slowly turning yaw, every tag fully in view
projected through the seed camera with 0.3 px corner noise, written as our MCAP
(CameraInfo + Detections, as the recorder writes them). The nominal map: the true one with
every tag off by 3 mm / 0.5 deg (seeded). Timed: the whole command (read the MCAP,
keyframes, multitag on the nominal map, the solve, marginals, the map, reports and PNG),
wall and process CPU, with the problem's size (frames, tags, factors, unknowns) and the
refined map's error against the truth. Two runs side by side on the same recording:
``--even --max-frames 300`` (300 frames spread evenly in time; the results' top-level keys,
as before) and the default (at most 600 frames with new views; the ``keyframes`` keys).
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from tagvio.camera_model import load_camera
from tagvio.tagmap import Tag, TagMap, build_map, load_map, save_map

REPO = Path(__file__).resolve().parent.parent
START_NS = 1_767_225_600_000_000_000


def _path(n: int, tag_map: TagMap) -> list[np.ndarray]:
    """T_WC along a lawnmower over the map (4 passes), 0.8-1.2 m, yaw turning, small tilt."""
    lo, hi = tag_map.extent()
    out = []
    for k in range(n):
        s = k / n
        lane = int(s * 4)
        u = (s * 4) % 1.0
        x = lo[0] + 0.4 + (hi[0] - lo[0] - 0.8) * (u if lane % 2 == 0 else 1 - u)
        y = lo[1] + 0.4 + (hi[1] - lo[1] - 0.8) * (lane + 0.5) / 4
        h = 1.0 + 0.2 * math.sin(2 * math.pi * 3 * s)
        R = Rotation.from_euler("zyx", [2 * math.pi * 2 * s, 0.05 * math.sin(9 * s), 0.05 * math.cos(7 * s)])
        T = np.eye(4)
        T[:3, :3] = R.as_matrix()
        T[:3, 3] = [x, y, -h]
        out.append(T)
    return out


def _disturbed(tag_map: TagMap, rng: np.random.Generator) -> TagMap:
    tags = []
    for t in tag_map:
        T = t.T_WA.copy()
        d = rng.normal(size=3)
        a = rng.normal(size=3)
        T[:3, 3] += d * 0.003 / np.linalg.norm(d)
        T[:3, :3] = Rotation.from_rotvec(a * math.radians(0.5) / np.linalg.norm(a)).as_matrix() @ T[:3, :3]
        tags.append(Tag(t.id, t.size, T))
    return build_map(tags, family=tag_map.family)


def write_recording(path: Path, tag_map: TagMap, n: int, rng: np.random.Generator) -> int:
    """An MCAP of ``n`` synthetic frames; returns the number of tag observations."""
    from services.estimator.detections import detections_from_corners
    from services.estimator.synth import visible_corners
    from services.recorder.mcapio import McapRecorder
    from tagvio import keys, wire
    from tagvio.clock import SimClock

    cam = load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml")
    clock = SimClock(START_NS)
    obs = 0
    with McapRecorder(path, clock=clock) as rec:
        info = wire.header("tagvio.CameraInfo/1", stamp_ns=START_NS, seq=1, source="camera")
        info.update(cam.to_message_fields())
        rec.write(keys.camera_info("uav0", cam.name), wire.encode(info), log_time_ns=START_NS)
        for k, T_WC in enumerate(_path(n, tag_map)):
            stamp = START_NS + k * 50_000_000
            vis = visible_corners(tag_map, cam, T_WC)
            tags = [(t, px + rng.normal(0.0, 0.3, size=(4, 2))) for t, px in sorted(vis.items())]
            obs += len(tags)
            det = detections_from_corners(stamp, tags, cam, tag_map, seq=k, source="synth")
            rec.write(keys.detections("uav0"), wire.encode(det, check=False), log_time_ns=stamp + 1)
    return obs


def run(quick: bool) -> dict[str, Any]:
    """Time the refinement of a 5-minute (quick: 1-minute) recording, keyframes and evenly spread frames."""
    truth = load_map(REPO / "configs" / "maps" / "seed-737.yaml")
    rng = np.random.default_rng(7)
    n = 1200 if quick else 6000
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        obs = write_recording(d / "rec.mcap", truth, n, rng)
        save_map(_disturbed(truth, rng), d / "nominal.yaml")
        runs = {name: _one(d, truth, keyframes) for name, keyframes in (("even", False), ("keyframes", True))}
    out: dict[str, Any] = {"recording_s": n / 20.0, "recording_frames": n, "recording_observations": obs}
    return out | runs["even"] | {"keyframes": runs["keyframes"], "nominal_error_mm": 3.0, "goal_s": 60.0}


def _one(d: Path, truth: TagMap, keyframes: bool) -> dict[str, Any]:
    """One ``tagvio map refine`` of d/rec.mcap from d/nominal.yaml: time, size and map error."""
    from apps.mapdiff import diff_rows
    from apps.maprefine import run as refine_run
    from services.estimator.maprefine import RefineOptions

    load = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    res = refine_run(
        d / "rec.mcap",
        d / "nominal.yaml",
        d / "refined.yaml",
        None,
        RefineOptions(keyframes=True) if keyframes else RefineOptions(keyframes=False, max_frames=300),
        lambda _s: None,
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    seen = [t for t, r in res.tags.items() if r.frames >= 20]
    err = {r["id"]: r for r in diff_rows(truth, res.tag_map)}
    e = np.array([err[t]["d_mm"] for t in seen])
    rot = np.array([err[t]["rot_deg"] for t in seen])
    return {
        "frames_used": res.frames,
        "observations_used": res.observations,
        "tags": len(res.tags),
        "unknowns": res.unknowns,
        "rounds": res.rounds,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "solve_s": round(res.seconds, 2),
        "tags_seen_20": len(seen),
        "map_error_rms_mm": round(float(np.sqrt(np.mean(e**2))), 4),
        "map_error_max_mm": round(float(e.max()), 4),
        "map_rot_rms_deg": round(float(np.sqrt(np.mean(rot**2))), 4),
        "factors": res.factors,
        "loadavg_1min_start": round(load, 2),
    }


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    head = [
        f"map refine, {r['recording_s']:.0f} s recording ({r['recording_frames']} frames, "
        f"{r['recording_observations']} tag observations), nominal map off by 3 mm / 0.5 deg per tag; "
        f"goal < {r['goal_s']:.0f} s",
        "| frames | used | observations | tags | factors | unknowns | wall s | CPU s | solve s | load "
        "| tags >= 20 views | error RMS mm | max mm | rot RMS deg |",
    ]
    rows = []
    for name, x in (("--even --max-frames 300", r), ("keyframes, 600 (default)", r["keyframes"])):
        rows.append(
            f"| {name} | {x['frames_used']} | {x['observations_used']} | {x['tags']} | {x['factors']} | "
            f"{x['unknowns']} | {x['wall_s']:.1f} | {x['cpu_s']:.1f} | {x['solve_s']:.1f} | "
            f"{x['loadavg_1min_start']:.1f} | {x['tags_seen_20']} | {x['map_error_rms_mm']:.3f} | "
            f"{x['map_error_max_mm']:.3f} | {x['map_rot_rms_deg']:.4f} |"
        )
    return head + rows


if __name__ == "__main__":
    import json
    import sys

    res = run("--quick" in sys.argv)
    print("\n".join(table(res)))
    if "--json" in sys.argv:
        print(json.dumps(res))
