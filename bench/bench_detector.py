"""Detector speed (core vs a bare pupil-apriltags call) and per-tag pose accuracy on rendered frames.

Speed: frames of the seed 737-tag map rendered by tagvio.render.Renderer (qr01-picam
calibration, 2 DN noise) from 0.8-1.6 m; per configuration the bare
``pupil_apriltags.Detector.detect`` and ``DetectorCore.detect`` (detection + map filter +
undistortion + both IPPE poses refined + the message dict) run interleaved on the same
frames; ``ratio`` = core / bare wall-time medians (goal <= 1.10 at 720x480, decimate 2, 1 thread);
``ratio_cpu`` = the same with process CPU time, which waiting for a core on a shared,
overloaded machine does not inflate.
``service_ms_p50`` is a real round trip: this process publishes a mono8 Frame through a
Zenoh router to a ``tagvio run detector`` process and waits for its Detections, one frame
at a time (encode + transport + decode + detect + encode + transport + decode);
``service_process_ms_p50`` is the service's own per-frame time from its Health.

Accuracy: random camera poses over the map (height 0.4-3 m, tilt <= 25 deg, any yaw);
per detected tag the best pose vs the truth T_CA, grouped by size class and distance, and
how well ``ambiguity_ratio`` separates right from flipped best solutions.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pupil_apriltags

from bench.bare_process import BareProcess
from bench.stack import BenchStack
from bench.zenoh_echo import ZenohEcho
from services.detector.config import Config
from services.detector.core import DetectorCore
from tagvio.camera_model import CameraModel, load_camera
from tagvio.geometry import invert, quat_to_rot, rotation_angle, transform
from tagvio.render import Effects, Renderer
from tagvio.tagmap import load_map, seed_size_class

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "configs" / "maps" / "seed-737.yaml"
DETECTIONS_BYTES = 27_250
"""The reply of the Zenoh echo: a 53-tag Detections of the round trip's frames, encoded."""
CAM720 = REPO / "configs" / "cameras" / "qr01-picam.yaml"


def _dispose_pupil(det: pupil_apriltags.Detector) -> None:
    """Free a pupil Detector detector-first (its own __del__ frees the family first and may crash)."""
    lib = det.libc
    if det.tag_detector_ptr is None:
        return
    lib.apriltag_detector_destroy.restype = None
    lib.apriltag_detector_destroy(det.tag_detector_ptr)
    det.tag_detector_ptr = None
    for name, fam in det.tag_families.items():
        f = getattr(lib, f"{name}_destroy")
        f.restype = None
        f(fam)
    det.tag_families = {}


def _bare(cfg: Config) -> pupil_apriltags.Detector:
    det = pupil_apriltags.Detector(
        families="tagStandard41h12",
        nthreads=cfg.nthreads,
        quad_decimate=cfg.quad_decimate,
        quad_sigma=cfg.quad_sigma,
        refine_edges=int(cfg.refine_edges),
        decode_sharpening=cfg.decode_sharpening,
    )
    # pupil casts decode_sharpening to int; give the bare call the same setting as the core
    det.tag_detector_ptr.contents.decode_sharpening = ctypes.c_double(cfg.decode_sharpening).value
    return det


def _camera_poses(rng: np.random.Generator, n: int, h_lo: float, h_hi: float, tilt_deg: float) -> list:
    import cv2

    poses = []
    for _ in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        tilt = np.radians(rng.uniform(0.0, tilt_deg))
        az = rng.uniform(-np.pi, np.pi)
        R = (
            cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0]
            @ cv2.Rodrigues(np.array([np.cos(az) * tilt, np.sin(az) * tilt, 0.0]))[0]
        )
        p = [rng.uniform(0.8, 4.1), rng.uniform(0.8, 2.65), -rng.uniform(h_lo, h_hi)]
        poses.append(transform(R, p))
    return poses


def _frames(
    camera: CameraModel, n: int, seed: int = 0, h_lo: float = 0.8, h_hi: float = 1.6
) -> list[np.ndarray]:
    tag_map = load_map(MAP)
    r = Renderer(tag_map, camera, Effects(noise_sigma=2.0), seed=seed)
    return [r.render(T) for T in _camera_poses(np.random.default_rng(seed), n, h_lo, h_hi, 10.0)]


def _scaled(camera: CameraModel, width: int, height: int) -> CameraModel:
    s = width / camera.width
    K = camera.K.copy()
    K[:2] *= s
    K[0, 2] = (width - 1) / 2.0
    K[1, 2] = (height - 1) / 2.0
    return CameraModel(width, height, K, camera.D, camera.model, name=f"{camera.name}-{width}")


def _time_pair(cfg: Config, camera: CameraModel, frames: list[np.ndarray], reps: int) -> dict[str, Any]:
    tag_map = load_map(MAP)
    bare = _bare(cfg)
    core = DetectorCore(cfg, tag_map, camera)
    tb, tc, cb, cc, ntags = [], [], [], [], []
    try:
        for img in frames:  # warm-up
            bare.detect(img)
            core.detect(img, stamp_ns=1)
        for _ in range(reps):
            for img in frames:
                c0, t0 = time.process_time(), time.perf_counter()
                bare.detect(img)
                c1, t1 = time.process_time(), time.perf_counter()
                msg = core.detect(img, stamp_ns=1)
                c2, t2 = time.process_time(), time.perf_counter()
                tb.append((t1 - t0) * 1e3)
                tc.append((t2 - t1) * 1e3)
                cb.append((c1 - c0) * 1e3)
                cc.append((c2 - c1) * 1e3)
                ntags.append(len(msg["tags"]))
    finally:
        _dispose_pupil(bare)
        core.close()
    b, c = float(np.median(tb)), float(np.median(tc))
    # per-frame ratio medians are steadier on a shared machine than a ratio of medians
    per = np.array(tc) / np.array(tb)
    return {
        "bare_ms_p50": b,
        "core_ms_p50": c,
        "ratio": c / b,
        "ratio_per_frame_p50": float(np.median(per)),
        # CPU time of this process (all threads): immune to waiting for a core on a shared machine
        "bare_cpu_ms_p50": float(np.median(cb)),
        "core_cpu_ms_p50": float(np.median(cc)),
        "ratio_cpu": float(np.median(cc) / np.median(cb)),
        "tags_per_frame": float(np.mean(ntags)),
        "n": len(tb),
    }


def _round_trips(
    bus: Any, frames: list[np.ndarray], n: int, bare: Any, bare_proc: BareProcess, echo: ZenohEcho
) -> dict[str, list[float]]:
    """Publish frames one at a time and time each until its Detections arrive, ms (5 warm-up).

    Before each, the bare detector ``bare`` runs once on the same frame here, then
    ``bare_proc`` (the bare detector in a child process, bench/bare_process.py) once, then
    the frame goes to ``echo`` and back (Zenoh alone, bench/zenoh_echo.py): the lists
    ``rtt``, ``bare``, ``bare_process``, ``echo``, all interleaved. This VM's speed moves
    by 1.4x within seconds (a bare p50 of 10.7 ms just before a 100-frame round trip run,
    7.5 ms just after it, 2026-12-17), so only references taken between the round trips
    make their ratios mean something.
    """
    from services.camera.core import FrameEncoder
    from tagvio import keys, wire

    got: dict[int, float] = {}
    cv = threading.Condition()

    def on_det(msg: dict[str, Any], _k: str) -> None:
        with cv:
            got[msg["stamp_ns"]] = time.perf_counter()
            cv.notify_all()

    bus.subscribe(keys.detections("uav0"), on_det, expect="tagvio.Detections/1")
    pub = bus.publisher(keys.image("uav0", "down"), heavy=True)
    enc = FrameEncoder("down")
    rtt: list[float] = []
    ref: list[float] = []
    proc: list[float] = []
    echoed: list[float] = []
    stamp = 1_700_000_000_000_000_000
    deadline = time.monotonic() + 30.0
    warm = 0
    while len(rtt) < n and time.monotonic() < deadline + n:
        img = frames[(len(rtt) + warm) % len(frames)]
        stamp += 1
        msg = enc.encode(img, stamp_ns=stamp, seq=pub.next_seq(), source="bench-camera")
        tb = time.perf_counter()
        bare.detect(img)
        t_bare = (time.perf_counter() - tb) * 1e3
        t_proc = bare_proc.round_trip(img)
        t_echo = echo.round_trip(wire.encode(msg, check=False))
        t0 = time.perf_counter()
        pub.put(msg, check=False)  # as the camera publishes its frames (validate_output false)
        with cv:
            cv.wait_for(lambda s=stamp: s in got, timeout=2.0)
        if stamp in got:
            if warm < 5:
                warm += 1
            else:
                rtt.append((got[stamp] - t0) * 1e3)
                ref.append(t_bare)
                proc.append(t_proc)
                echoed.append(t_echo)
        elif time.monotonic() > deadline:
            break
    return {"rtt": rtt, "bare": ref, "bare_process": proc, "echo": echoed}


def _service_round_trip(frames: list[np.ndarray], camera: CameraModel, n: int) -> dict[str, Any]:
    """Frame -> router -> detector process -> Detections -> here, one frame in flight at a time."""
    from services.camera.core import camera_info_message
    from tagvio import keys, wire
    from tagvio.bus import Bus

    tmp = tempfile.TemporaryDirectory(prefix="tagvio-bench-detector-")
    stack = BenchStack(Path(tmp.name))
    old = os.environ.get("TAGVIO_ZENOH_CONNECT")
    os.environ["TAGVIO_ZENOH_CONNECT"] = stack.endpoint
    try:
        stack.start("detector", "detector", "--map", str(MAP), "--set", "camera_info_timeout_s=1")
        info_bytes = wire.encode(camera_info_message(camera, name="down", stamp_ns=1, seq=1, source="bench"))
        health: list[dict[str, Any]] = []
        with Bus("bench-camera") as bus:
            bus.serve(keys.camera_info("uav0", "down"), lambda: info_bytes)
            bus.subscribe(keys.health("uav0", "detector"), lambda m, _k: health.append(m))
            bare = _bare(Config())
            h, w = frames[0].shape
            bare_proc = BareProcess(w, h)
            echo = ZenohEcho(bus, DETECTIONS_BYTES)
            try:
                got = _round_trips(bus, frames, n, bare, bare_proc, echo)
            finally:
                echo.close()
                bare_proc.close()
                _dispose_pupil(bare)
            rtt, ref, bp = got["rtt"], got["bare"], got["bare_process"]
            # what is left of each round trip after the bare detect and Zenoh's own round trip
            own = np.array(rtt) - np.array(ref) - np.array(got["echo"])
            time.sleep(1.2)
        proc = [h["latency_ms"]["process"]["p50"] for h in health if "process" in h["latency_ms"]]
        det = [h["latency_ms"]["detect"]["p50"] for h in health if "detect" in h["latency_ms"]]
        return {
            "service_ms_p50": float(np.median(rtt)) if rtt else float("nan"),
            "service_ms_p99": float(np.percentile(rtt, 99)) if rtt else float("nan"),
            "service_process_ms_p50": proc[-1] if proc else float("nan"),
            "service_detect_ms_p50": det[-1] if det else float("nan"),
            "service_n": len(rtt),
            "service_bare_interleaved_ms_p50": float(np.median(ref)) if ref else float("nan"),
            "service_ratio_interleaved": float(np.median(rtt) / np.median(ref)) if rtt else float("nan"),
            "bare_process_ms_p50": float(np.median(bp)) if bp else float("nan"),
            "bare_process_over_bare": float(np.median(bp) / np.median(ref)) if bp else float("nan"),
            "service_ratio_bare_process": float(np.median(rtt) / np.median(bp)) if bp else float("nan"),
            "zenoh_echo_ms_p50": float(np.nanmedian(got["echo"])) if rtt else float("nan"),
            "service_own_ms_p50": float(np.nanmedian(own)) if rtt else float("nan"),
        }
    finally:
        if old is None:
            os.environ.pop("TAGVIO_ZENOH_CONNECT", None)
        else:
            os.environ["TAGVIO_ZENOH_CONNECT"] = old
        stack.close()
        tmp.cleanup()


DIST_BINS = (0.0, 0.75, 1.5, 2.5, 4.0)


def _pose_rows(n_frames: int, seed: int) -> list[dict[str, Any]]:
    """Per detected tag with poses: size class, distance, best-pose errors, flip, ambiguity."""
    tag_map = load_map(MAP)
    camera = load_camera(CAM720)
    r = Renderer(tag_map, camera, Effects(noise_sigma=2.0), seed=seed)
    core = DetectorCore(Config(), tag_map, camera)
    rows: list[dict[str, Any]] = []
    try:
        for T_WC in _camera_poses(np.random.default_rng(seed), n_frames, 0.4, 3.0, 25.0):
            img = r.render(T_WC)
            T_CW = invert(T_WC)
            for t in core.detect(img, stamp_ns=1)["tags"]:
                if "poses" not in t:
                    continue
                T_true = T_CW @ tag_map.get(t["id"]).T_WA
                best, alt = t["poses"]
                e_best = np.degrees(rotation_angle(quat_to_rot(best["q"]), T_true[:3, :3]))
                e_alt = np.degrees(rotation_angle(quat_to_rot(alt["q"]), T_true[:3, :3]))
                dist = float(np.linalg.norm(T_true[:3, 3]))
                rows.append(
                    {
                        "cls": seed_size_class(t["id"]),
                        "dist": dist,
                        "pos_err_m": float(np.linalg.norm(np.asarray(best["p"]) - T_true[:3, 3])),
                        "rot_err_deg": float(e_best),
                        "flipped": bool(e_best > e_alt and e_best > 2.0),
                        "ratio": float(t["ambiguity_ratio"]),
                        "err_best_px": float(best["reproj_err_px"]),
                        "err_alt_px": float(alt["reproj_err_px"]),
                    }
                )
    finally:
        core.close()
    return rows


def _by_class_distance(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Error percentiles per size class and distance bin (flipped poses counted, not pooled)."""
    table = []
    for cls in ("XL", "L", "M", "S"):
        for lo, hi in itertools.pairwise(DIST_BINS):
            sel = [x for x in rows if x["cls"] == cls and lo <= x["dist"] < hi]
            if not sel:
                continue
            ok = [x for x in sel if not x["flipped"]]
            pe = np.array([x["pos_err_m"] for x in ok]) if ok else np.array([np.nan])
            pr = np.array([x["pos_err_m"] / x["dist"] for x in ok]) if ok else np.array([np.nan])
            re_ = np.array([x["rot_err_deg"] for x in ok]) if ok else np.array([np.nan])
            table.append(
                {
                    "cls": cls,
                    "dist": f"{lo:g}-{hi:g}",
                    "n": len(sel),
                    "flipped": sum(x["flipped"] for x in sel),
                    "pos_mm_p50": float(np.median(pe) * 1e3),
                    "pos_mm_p90": float(np.percentile(pe, 90) * 1e3),
                    "pos_pct_p50": float(np.median(pr) * 100),
                    "rot_deg_p50": float(np.median(re_)),
                    "rot_deg_p90": float(np.percentile(re_, 90)),
                }
            )
    return table


def _separation(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """How well max(err, floor) ratios separate right poses from flips, per floor and threshold."""
    flipped = np.array([x["flipped"] for x in rows], dtype=bool)
    eb = np.array([x["err_best_px"] for x in rows])
    ea = np.array([x["err_alt_px"] for x in rows])
    sep = []
    for floor in (0.0, 0.05, 0.1, 0.2):
        with np.errstate(all="ignore"):
            ratio = np.maximum(eb, floor) / np.maximum(ea, floor)
        ratio = np.where(np.isfinite(ratio), ratio, 1.0)
        for thr in (0.2, 0.3, 0.5, 0.7, 0.9):
            sep.append(
                {
                    "floor_px": floor,
                    "threshold": thr,
                    "right_kept_pct": float(np.mean(ratio[~flipped] < thr) * 100)
                    if (~flipped).any()
                    else np.nan,
                    "flips_rejected_pct": float(np.mean(ratio[flipped] >= thr) * 100)
                    if flipped.any()
                    else np.nan,
                }
            )
    return sep


def pose_accuracy(n_frames: int, seed: int = 3) -> dict[str, Any]:
    """Per-tag best-pose error vs truth on rendered frames, by size class and distance bin."""
    rows = _pose_rows(n_frames, seed)
    right = np.array([x["ratio"] for x in rows if not x["flipped"]])
    flip = np.array([x["ratio"] for x in rows if x["flipped"]])
    return {
        "frames": n_frames,
        "tags": len(rows),
        "flipped": int(flip.size),
        "ratio_right_p50": float(np.median(right)) if right.size else float("nan"),
        "ratio_flipped_p50": float(np.median(flip)) if flip.size else float("nan"),
        "ratio_flipped_min": float(flip.min()) if flip.size else float("nan"),
        "by_class_distance": _by_class_distance(rows),
        "separation": _separation(rows),
    }


def run(quick: bool) -> dict[str, Any]:
    """Timing grid, the headline 720x480 decimate-2 numbers, the service round trip, pose accuracy."""
    cam720 = load_camera(CAM720)
    cam1280 = _scaled(cam720, 1280, 800)
    nf = 4 if quick else 8
    reps = 3 if quick else 6
    frames = {(720, 480): _frames(cam720, nf), (1280, 800): _frames(cam1280, nf)}
    cams = {(720, 480): cam720, (1280, 800): cam1280}
    grid = []
    head: dict[str, Any] = {}
    for size in ((720, 480), (1280, 800)):
        for dec in (2.0, 1.0):
            for th in (1, 2):
                cfg = Config(quad_decimate=dec, nthreads=th)
                res = _time_pair(cfg, cams[size], frames[size], reps)
                res.update(size=f"{size[0]}x{size[1]}", decimate=dec, threads=th)
                grid.append(res)
                if size == (720, 480) and dec == 2.0 and th == 1:
                    head = res
    # fewer tags per frame (camera 0.35-0.5 m above the floor): the per-tag share of the overhead
    near = _time_pair(Config(), cam720, _frames(cam720, nf, seed=1, h_lo=0.35, h_hi=0.5), reps)
    near.update(size="720x480 near", decimate=2.0, threads=1)
    grid.insert(1, near)
    # the same frames without poses: what the detection + map filter + message alone cost
    nopose = _time_pair(Config(poses=False), cam720, frames[(720, 480)], reps)
    nopose.update(size="720x480 nopose", decimate=2.0, threads=1)
    grid.insert(2, nopose)
    svc = _service_round_trip(frames[(720, 480)], cam720, 30 if quick else 100)
    out: dict[str, Any] = {
        "bare_ms_p50": head["bare_ms_p50"],
        "core_ms_p50": head["core_ms_p50"],
        "ratio": head["ratio"],
        "ratio_per_frame_p50": head["ratio_per_frame_p50"],
        "bare_cpu_ms_p50": head["bare_cpu_ms_p50"],
        "core_cpu_ms_p50": head["core_cpu_ms_p50"],
        "ratio_cpu": head["ratio_cpu"],
        "tags_per_frame": head["tags_per_frame"],
        **svc,
        "service_ratio": svc["service_ms_p50"] / head["bare_ms_p50"],
        "service_mode": "real Zenoh round trip: publish Frame -> router -> detector process -> Detections",
        "grid": grid,
        "pose_accuracy": pose_accuracy(12 if quick else 40),
    }
    return out


def table(res: dict[str, Any]) -> list[str]:
    """Printed lines: the headline, the grid, the accuracy table and the ambiguity separation."""
    lines = [
        f"720x480 decimate 2, 1 thread ({res['tags_per_frame']:.1f} tags/frame): bare pupil-apriltags "
        f"{res['bare_ms_p50']:.2f} ms, core {res['core_ms_p50']:.2f} ms, ratio {res['ratio']:.3f} "
        f"(per-frame median {res['ratio_per_frame_p50']:.3f}; goal <= 1.10); CPU time: bare "
        f"{res['bare_cpu_ms_p50']:.2f} ms, core {res['core_cpu_ms_p50']:.2f} ms, ratio {res['ratio_cpu']:.3f}",
        f"service round trip p50 {res['service_ms_p50']:.2f} ms (p99 {res['service_ms_p99']:.2f}), "
        f"in-service p50 {res['service_process_ms_p50']:.2f} ms (detect {res['service_detect_ms_p50']:.2f}), "
        f"round trip / bare {res['service_ratio']:.2f}, n={res['service_n']}; "
        f"/ the bare detect run between the round trips ({res.get('service_bare_interleaved_ms_p50', float('nan')):.2f} ms) "
        f"{res.get('service_ratio_interleaved', float('nan')):.2f} (goal <= 1.10)",
        f"the bare detector in a child process (shared-memory image, a pipe each way), interleaved: "
        f"{res.get('bare_process_ms_p50', float('nan')):.2f} ms, "
        f"{res.get('bare_process_over_bare', float('nan')):.2f} x the bare here; "
        f"service round trip / it {res.get('service_ratio_bare_process', float('nan')):.2f}; "
        f"Zenoh alone (the frame out, {DETECTIONS_BYTES} B back, no work) {res.get('zenoh_echo_ms_p50', float('nan')):.2f} ms; "
        f"the round trip - bare - Zenoh alone (the service's own) {res.get('service_own_ms_p50', float('nan')):.2f} ms",
        "",
        f"{'size':>14} {'dec':>4} {'thr':>3} {'tags':>5} {'bare ms':>8} {'core ms':>8} {'ratio':>6} "
        f"{'bare cpu':>8} {'core cpu':>8} {'ratio':>6}",
    ]
    for g in res["grid"]:
        lines.append(
            f"{g['size']:>14} {g['decimate']:>4g} {g['threads']:>3} {g['tags_per_frame']:>5.1f} "
            f"{g['bare_ms_p50']:>8.2f} {g['core_ms_p50']:>8.2f} {g['ratio']:>6.3f} "
            f"{g['bare_cpu_ms_p50']:>8.2f} {g['core_cpu_ms_p50']:>8.2f} {g['ratio_cpu']:>6.3f}"
        )
    pa = res["pose_accuracy"]
    lines += [
        "",
        f"pose accuracy: {pa['frames']} frames, {pa['tags']} tags with poses, {pa['flipped']} flipped best solutions",
        f"{'class':>5} {'dist m':>8} {'n':>4} {'flip':>4} {'pos mm p50':>10} {'p90':>7} {'% dist':>7} "
        f"{'rot deg p50':>11} {'p90':>6}",
    ]
    for r in pa["by_class_distance"]:
        lines.append(
            f"{r['cls']:>5} {r['dist']:>8} {r['n']:>4} {r['flipped']:>4} {r['pos_mm_p50']:>10.1f} "
            f"{r['pos_mm_p90']:>7.1f} {r['pos_pct_p50']:>7.2f} {r['rot_deg_p50']:>11.2f} {r['rot_deg_p90']:>6.2f}"
        )
    lines += [
        "",
        f"ambiguity ratio: right p50 {pa['ratio_right_p50']:.3f}, flipped p50 {pa['ratio_flipped_p50']:.3f} "
        f"(min {pa['ratio_flipped_min']:.3f})",
        "ratio_f = max(err_best, f) / max(err_alt, f); keep a tag's best pose if ratio_f < threshold",
        f"{'floor f px':>10} {'threshold':>9} {'right kept %':>12} {'flips rejected %':>16}",
    ]
    for s in pa["separation"]:
        lines.append(
            f"{s['floor_px']:>10g} {s['threshold']:>9g} {s['right_kept_pct']:>12.1f} {s['flips_rejected_pct']:>16.1f}"
        )
    return lines


if __name__ == "__main__":
    from bench import script_main

    script_main(run, table)
