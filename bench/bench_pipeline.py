"""End-to-end latency, capture stamp -> ODOMETRY bytes out of px4bridge, with live processes.

Set-up (everything on 127.0.0.1, one private router on a free port):

    camera (images, pre-rendered 720x480 mono8 frames, looped at rate_hz)
      -> detector (default config: decimate 2, 1 thread) -> estimator (default: multitag)
      -> px4bridge (udpin on a free UDP port) -> UDP -> this process

This process plays a tiny PX4: HEARTBEAT (MAV_AUTOPILOT_PX4) at 1 Hz and answers the
bridge's TIMESYNC requests with its own clock, the UNIX clock minus 37 s, so the bridge
must really map stamps. Every ODOMETRY datagram is stamped on arrival (``time.time_ns``,
the same host clock the camera stamps frames with); its ``time_usec`` (capture time in the
autopilot clock) plus 37 s gives back the capture stamp, matched to the nearest
VisionPose stamp seen on Zenoh (frames are >= 16 ms apart; the timesync error is << 1 ms
and is reported as ``time_usec_err_us``).

Per run (camera rate, estimator method): ``e2e_ms`` = ODOMETRY arrival - capture stamp
(p50/p99/max over the frames of the measuring window), per-stage arrival ages at this
process (Detections, VisionPose), ``dropped_frac`` = 1 - ODOMETRY matched / frames the
camera published in the window (frames counted by the Frame seq the Detections carry),
``delivered_hz``, and ``throughput_ratio`` = delivered_hz / min(offered rate, bare
detector rate), the bare rate being 1 / the bare pupil-apriltags median on the same frames
measured in this process just before the run. A ``max`` run offers frames at 1.5 x the
bare rate: its ``delivered_hz / bare_hz`` is the saturated pipeline throughput over bare
detector throughput.

``python -m bench.bench_pipeline [--quick] [--profile DIR]``: ``--profile`` runs the
services under ``python -m cProfile`` (main threads only: Zenoh callback threads are not
profiled) and prints their top functions by cumulative time.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.stack import BenchStack
from tagvio.geometry import transform

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "configs" / "maps" / "seed-737.yaml"
CAM720 = REPO / "configs" / "cameras" / "qr01-picam.yaml"
AP_OFFSET_NS = -37_000_000_000
"""The tiny autopilot's clock = UNIX - 37 s (like the px4bridge live test)."""
MATCH_NS = 5_000_000


def _pct(a: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _stats_ms(a: list[float]) -> dict[str, float]:
    return {"p50": _pct(a, 50), "p99": _pct(a, 99), "max": float(max(a)) if a else float("nan"), "n": len(a)}


class MiniPX4:
    """A PX4-like MAVLink peer on UDP: heartbeats, TIMESYNC answers, ODOMETRY recorded on arrival."""

    def __init__(self, bridge_port: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self._mavlink = mavlink
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.to = ("127.0.0.1", bridge_port)
        self.lock = threading.Lock()
        self.odometry: list[tuple[int, int, int]] = []  # (arrival ns, time_usec, quality)
        self.timesync_answered = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mini-px4", daemon=True)

    @staticmethod
    def now_ap_ns() -> int:
        """The autopilot clock."""
        return time.time_ns() + AP_OFFSET_NS

    def _send(self, msg: Any) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(msg.pack(self.mav), self.to)

    def _heartbeat(self) -> None:
        m = self._mavlink
        self._send(
            self.mav.heartbeat_encode(
                m.MAV_TYPE_QUADROTOR,
                m.MAV_AUTOPILOT_PX4,
                m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                0,
                m.MAV_STATE_STANDBY,
            )
        )

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                self._heartbeat()
                next_hb = time.monotonic() + 1.0
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if not r:
                continue
            try:
                data, _ = self.sock.recvfrom(65535)
            except OSError:
                continue
            t = time.time_ns()
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # a bad datagram is not ours to judge here
                continue
            for msg in msgs:
                kind = msg.get_type()
                if kind == "ODOMETRY":
                    with self.lock:
                        self.odometry.append((t, int(msg.time_usec), int(msg.quality)))
                elif kind == "TIMESYNC" and msg.tc1 == 0:
                    self._send(self.mav.timesync_encode(self.now_ap_ns(), msg.ts1))
                    self.timesync_answered += 1

    def take(self) -> list[tuple[int, int, int]]:
        """ODOMETRY received since the last call."""
        with self.lock:
            out, self.odometry = self.odometry, []
        return out

    def __enter__(self) -> MiniPX4:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


def loop_poses(n: int, scale: float = 1.0) -> list[np.ndarray]:
    """T_WC of ``n`` views along a closed loop over the seed map (1.2 m up, 0.35 m radius, 10 deg
    tilt, yaw swinging 0.4 rad): consecutive views, the last one included, are ~9 cm apart, as a
    camera moving at 1.8 m/s at 20 Hz sees them. The estimators' jump gate holds a pose that
    jumps further than 0.3 m, so a stream of unrelated views would publish almost nothing.

    ``scale`` shrinks the radius and the yaw swing: at ``scale`` = 20 / rate the views played at
    ``rate`` Hz show the same speeds as the unscaled ones at 20 Hz (:data:`LOOP_RATE_HZ`).
    """
    poses = []
    for k in range(n):
        a = 2.0 * np.pi * k / n
        yaw = 0.4 * scale * np.sin(a)
        R = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0] @ cv2.Rodrigues(np.radians([10.0, 0.0, 0.0]))[0]
        r = 0.35 * scale
        poses.append(transform(R, [2.45 + r * np.cos(a), 1.7 + r * np.sin(a), -1.2]))
    return poses


def prepare_frames(folder: Path, n: int, scale: float = 1.0) -> list[np.ndarray]:
    """Render ``n`` 720x480 frames of the seed map along :func:`loop_poses` as PGM files."""
    from tagvio.camera_model import load_camera
    from tagvio.render import Effects, Renderer
    from tagvio.tagmap import load_map

    r = Renderer(load_map(MAP), load_camera(CAM720), Effects(noise_sigma=2.0), seed=5)
    frames = [r.render(T) for T in loop_poses(n, scale)]
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i:03d}.pgm"), img)
    return frames


LOOP_RATE_HZ = 20.0
"""The rate at which :func:`loop_poses` (unscaled) shows a plausible flight (1.8 m/s, 2 rad/s yaw)."""


def frames_for_rate(work: Path, n: int, rate_hz: float) -> Path:
    """The folder of frames the camera plays at ``rate_hz``: the same motion per second at any rate.

    Up to :data:`LOOP_RATE_HZ`, the loop rendered for the whole bench (``work/frames``). Faster,
    a loop shrunk by LOOP_RATE_HZ / rate (rendered once per rate): played at 169 Hz the
    unscaled loop would be a camera circling at 16 m/s, and a detector that can take only
    every 4th frame then sees 37 cm jumps, which the estimator's 0.3 m jump gate holds (no
    pose, so no ODOMETRY): the saturation runs would measure the gate, not the throughput.
    """
    if rate_hz <= LOOP_RATE_HZ:
        return work / "frames"
    folder = work / f"frames-{rate_hz:g}hz"
    if not folder.is_dir():
        prepare_frames(folder, n, LOOP_RATE_HZ / rate_hz)
    return folder


def bare_ms(
    frames: list[np.ndarray], seconds: float, cpus: set[int] | None = None, wait: Any = None
) -> tuple[list[float], list[float]]:
    """Bare pupil-apriltags per-frame wall and thread-CPU ms (default detector config) for ~``seconds``.

    ``cpus``: this thread runs on those cores meanwhile (the one-core runs' reference).
    ``wait``: called before each frame (None: back to back); :func:`paced` makes it a live
    camera's rate, see :func:`bare_pacing` for why that is another reference.
    """
    from bench.bench_detector import _bare, _dispose_pupil
    from services.detector.config import Config

    det = _bare(Config())
    out: list[float] = []
    cpu: list[float] = []
    before = os.sched_getaffinity(0)
    if cpus:
        os.sched_setaffinity(0, cpus)  # pid 0: this thread only
    try:
        for img in frames[:3]:
            det.detect(img)
        end = time.monotonic() + seconds
        while time.monotonic() < end or len(out) < len(frames):
            for img in frames:
                if wait is not None:
                    wait()
                c0 = time.thread_time()
                t0 = time.perf_counter()
                det.detect(img)
                out.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.thread_time() - c0) * 1e3)
    finally:
        os.sched_setaffinity(0, before)
        _dispose_pupil(det)
    return out, cpu


def paced(rate_hz: float) -> Any:
    """A ``wait`` for :func:`bare_ms` that sleeps until the next slot of a ``rate_hz`` clock."""
    period = 1.0 / rate_hz
    slot = [time.monotonic()]

    def wait() -> None:
        slot[0] = max(slot[0] + period, time.monotonic())
        time.sleep(max(0.0, slot[0] - time.monotonic()))

    return wait


def _spin(seconds: float) -> Any:
    def wait() -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass

    return wait


def bare_pacing(frames: list[np.ndarray]) -> dict[str, float]:
    """Bare detect thread-CPU ms p50: back to back, at 20 Hz (sleeping between), after a 40 ms spin.

    Why: on this VM a core that slept 10-40 ms runs the next detection ~1.5x slower than one
    kept busy (measured 2026-12-17: 6.0-6.7 ms back to back, 9.4-9.8 ms after a 10 or 40 ms
    sleep, 6.3 ms after a 40 ms busy spin, 6.9 ms after 40 ms of cache-thrashing numpy: the
    idle state, not the caches). Every service of a live 20 Hz pipeline wakes from such a
    sleep per frame, so a ratio against the back-to-back bare counts the platform's
    wake-up as tagvio's cost; the 20 Hz bare is the like-for-like reference for the paced
    runs (``bare_paced_*`` keys). A Raspberry Pi's ondemand governor does the same.
    """
    out = {}
    for name, wait in (("back_to_back", None), ("paced_20hz", paced(20.0)), ("spin_40ms", _spin(0.04))):
        _, cpu = bare_ms(frames, 1.0, wait=wait)
        out[name] = float(np.median(cpu))
    out["paced_over_back_to_back"] = out["paced_20hz"] / out["back_to_back"]
    return out


def _med_us(fn: Any, n: int) -> dict[str, float]:
    """Median wall and thread-CPU microseconds of ``fn()`` over ``n`` calls."""
    w, c = [], []
    for _ in range(n):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        fn()
        w.append(time.perf_counter() - t0)
        c.append(time.thread_time() - c0)
    return {"wall_us": float(np.median(w) * 1e6), "cpu_us": float(np.median(c) * 1e6)}


def hot_path(frames: list[np.ndarray], n: int) -> dict[str, Any]:
    """In-process cost of each per-frame step outside the C detector, on the pipeline's frames.

    Frame path (camera -> detector): FrameEncoder.encode (the pixel copy), wire.encode with
    and without validation (msgpack copies the 345 kB into its buffer; validation unpacks it
    again), Zenoh's ZBytes.to_bytes (the receive-side copy), wire.decode (msgpack copies the
    bin again), frame_to_gray (a view), the detector's copy into its aligned image; then the
    messages after it: the core's Python per frame (detect - bare), Detections and
    VisionPose encode/decode (and validate, the dict as built: a direct hand-over), the
    estimator update (multitag), the bridge's ODOMETRY. ``separate_sum_us`` and
    ``direct_sum_us`` add up the steps each deployment pays per frame (thread CPU).
    """
    from bench.bench_detector import _bare, _dispose_pupil
    from services.detector.config import Config
    from services.detector.core import DetectorCore, frame_to_gray
    from services.estimator.factory import make_estimator
    from tagvio import wire
    from tagvio.camera_model import load_camera
    from tagvio.tagmap import load_map
    from tagvio.vehicle import load_vehicle

    cam = load_camera(CAM720)
    tag_map = load_map(MAP)
    out: dict[str, Any] = {}
    fmsg = _hot_frame(frames[0], n, out)
    gray = frame_to_gray(wire.decode(wire.encode(fmsg), "tagvio.Frame/1"))
    core = DetectorCore(Config(), tag_map, cam)
    bare = _bare(Config())
    est = make_estimator("multitag", tag_map, load_vehicle("qr01").T_BC, cam)
    try:
        nd = max(5, n // 20)
        out["bare_detect"] = _med_us(lambda: bare.detect(gray), nd)
        out["core_detect"] = _med_us(lambda: core.detect(gray, stamp_ns=fmsg["stamp_ns"]), nd)
        det = core.detect(gray, stamp_ns=fmsg["stamp_ns"], seq=1, frame_seq=1, camera_name="down")
        raw = core.detect_raw(gray)
        out["core_assemble"] = _med_us(
            lambda: core.assemble(raw, width=gray.shape[1], height=gray.shape[0], stamp_ns=fmsg["stamp_ns"]),
            nd,
        )
        vo = _hot_messages(det, est, n, nd, out)
        out["bridge_vision_pose_to_odometry"] = _hot_bridge(vo, n)
    finally:
        core.close()
        _dispose_pupil(bare)
    _hot_sums(out)
    return out


def _hot_frame(img: np.ndarray, n: int, out: dict[str, Any]) -> dict[str, Any]:
    """The Frame's steps camera -> detector; the Frame message."""
    import zenoh

    from services.camera.core import FrameEncoder
    from services.detector.core import frame_to_gray
    from tagvio import wire

    enc = FrameEncoder("down", "mono8", False, 90)
    fmsg = enc.encode(img, stamp_ns=time.time_ns(), seq=1, source="camera")
    fbytes = wire.encode(fmsg)
    z = zenoh.ZBytes(fbytes)
    fdec = wire.decode(fbytes, "tagvio.Frame/1")
    gray = frame_to_gray(fdec)
    out["frame_encode"] = _med_us(lambda: enc.encode(img, stamp_ns=1, seq=1, source="camera"), n)
    out["frame_wire_encode_checked"] = _med_us(lambda: wire.encode(fmsg), n)
    out["frame_wire_encode_unchecked"] = _med_us(lambda: wire.encode(fmsg, check=False), n)
    out["zbytes_to_bytes"] = _med_us(z.to_bytes, n)
    out["frame_wire_decode"] = _med_us(lambda: wire.decode(fbytes, "tagvio.Frame/1"), n)
    out["frame_to_gray"] = _med_us(lambda: frame_to_gray(fdec), n)
    buf = np.empty_like(gray)
    out["image_copy"] = _med_us(lambda: np.copyto(buf, gray), n)
    return fmsg


def _hot_messages(det: dict[str, Any], est: Any, n: int, nd: int, out: dict[str, Any]) -> dict[str, Any]:
    """Detections and VisionPose on the wire and as dicts, and the estimate; the decoded VisionPose."""
    from tagvio import wire

    dbytes = wire.encode(det)
    out["detections_tags"] = len(det["tags"])
    out["detections_bytes"] = len(dbytes)
    out["detections_encode_checked"] = _med_us(lambda: wire.encode(det), n)
    out["detections_encode_unchecked"] = _med_us(lambda: wire.encode(det, check=False), n)
    out["detections_decode"] = _med_us(lambda: wire.decode(dbytes, "tagvio.Detections/1"), n)
    out["detections_validate_dict"] = _med_us(lambda: wire.validate(det), n)
    ddec = wire.decode(dbytes, "tagvio.Detections/1")
    out["estimate_multitag"] = _med_us(lambda: est.update(ddec, None), nd)
    vo = est.update(ddec, None)
    vo.update(seq=1, source="estimator-main")
    vbytes = wire.encode(vo)
    out["vision_pose_bytes"] = len(vbytes)
    out["vision_pose_encode_checked"] = _med_us(lambda: wire.encode(vo), n)
    out["vision_pose_encode_unchecked"] = _med_us(lambda: wire.encode(vo, check=False), n)
    out["vision_pose_decode"] = _med_us(lambda: wire.decode(vbytes, "tagvio.VisionPose/1"), n)
    out["vision_pose_validate_dict"] = _med_us(lambda: wire.validate(vo), n)
    return wire.decode(vbytes, "tagvio.VisionPose/1")


def _hot_bridge(vdec: dict[str, Any], n: int) -> dict[str, float]:
    """The bridge's VisionPose -> ODOMETRY, linked, unsynced (the same encoding work as mapped)."""
    from pymavlink.dialects.v20 import common as mavlink

    from services.px4bridge.config import Config as BridgeConfig
    from services.px4bridge.core import BridgeCore
    from tagvio.clock import WallClock

    bridge = BridgeCore(BridgeConfig(timesync_wait_s=0.0), WallClock())
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = ap.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY
    ).pack(ap)
    bridge.receive(hb)  # bound and linked

    def odometry() -> None:
        vdec["stamp_ns"] = time.time_ns()  # each call a new pose
        if not bridge.on_vision_pose(vdec):
            raise RuntimeError("bridge dropped the pose")

    return _med_us(odometry, n)


SEPARATE_STEPS = (
    "frame_encode",
    "frame_wire_encode_checked",
    "zbytes_to_bytes",
    "frame_wire_decode",
    "core_detect",
    "detections_encode_unchecked",
    "detections_decode",
    "estimate_multitag",
    "vision_pose_encode_checked",
    "vision_pose_decode",
    "bridge_vision_pose_to_odometry",
)
"""What one frame costs through four processes (the detector sends Detections unvalidated)."""
DIRECT_STEPS = (
    "frame_encode",
    "frame_to_gray",
    "core_detect",
    "estimate_multitag",
    "vision_pose_validate_dict",
    "bridge_vision_pose_to_odometry",
)
"""... and through one group with delivery direct, nobody outside listening."""


def _hot_sums(out: dict[str, Any]) -> None:
    for name, steps in (("separate", SEPARATE_STEPS), ("direct", DIRECT_STEPS)):
        total = sum(out[k]["cpu_us"] for k in steps)
        out[f"{name}_sum_us"] = total
        out[f"{name}_over_bare"] = total / out["bare_detect"]["cpu_us"]


class Listener:
    """A Zenoh session in this process: Detections, VisionPose and Health, stamped on arrival."""

    def __init__(self, bus: Any) -> None:
        from tagvio import keys

        self.lock = threading.Lock()
        self.det: list[tuple[int, int, int, int]] = []  # (stamp, frame_seq, arrival ns, n tags)
        self.vo: list[tuple[int, int, bool]] = []  # (stamp, arrival ns, valid)
        self.health: dict[str, dict[str, Any]] = {}
        bus.subscribe(keys.detections("uav0"), self._on_det, expect="tagvio.Detections/1")
        bus.subscribe(keys.vo("uav0", "main"), self._on_vo, expect="tagvio.VisionPose/1")
        bus.subscribe("tagvio/uav0/health/*", self._on_health, expect="tagvio.Health/1")

    def _on_det(self, m: dict[str, Any], _k: str) -> None:
        t = time.time_ns()
        with self.lock:
            self.det.append((m["stamp_ns"], int(m.get("frame_seq", -1)), t, len(m["tags"])))

    def _on_vo(self, m: dict[str, Any], _k: str) -> None:
        t = time.time_ns()
        with self.lock:
            self.vo.append((m["stamp_ns"], t, bool(m["valid"])))

    def _on_health(self, m: dict[str, Any], _k: str) -> None:
        with self.lock:
            self.health[m["source"]] = m

    def healthy_since(self, sources: tuple[str, ...], since_ns: int) -> bool:
        """True once each of ``sources`` has sent a Health stamped after ``since_ns``."""
        with self.lock:
            return all(s in self.health and self.health[s]["stamp_ns"] > since_ns for s in sources)

    def take(self) -> tuple[list[tuple[int, int, int, int]], list[tuple[int, int, bool]]]:
        """Everything received since the last call."""
        with self.lock:
            d, v = self.det, self.vo
            self.det, self.vo = [], []
        return d, v


def analyse(
    det: list[tuple[int, int, int, int]],
    vo: list[tuple[int, int, bool]],
    odo: list[tuple[int, int, int]],
    t0_ns: int,
    t1_ns: int,
) -> dict[str, Any]:
    """Latencies and drops of frames captured in [t0_ns, t1_ns) (pure; see the module doc)."""
    det_w = [d for d in det if t0_ns <= d[0] < t1_ns]
    vo_by_stamp = {v[0]: v for v in vo}
    vo_stamps = np.array(sorted(vo_by_stamp), dtype=np.int64)
    e2e, err_us, matched = [], [], set()
    for t_arr, time_usec, _q in odo:
        est = time_usec * 1000 - AP_OFFSET_NS
        if vo_stamps.size == 0:
            break
        i = int(np.searchsorted(vo_stamps, est))
        cand = [vo_stamps[j] for j in (i - 1, i) if 0 <= j < vo_stamps.size]
        best = min(cand, key=lambda s: abs(int(s) - est))
        if abs(int(best) - est) > MATCH_NS or not (t0_ns <= best < t1_ns) or int(best) in matched:
            continue
        matched.add(int(best))
        e2e.append((t_arr - int(best)) / 1e6)
        err_us.append((est - int(best)) / 1e3)
    seqs = sorted({d[1] for d in det_w if d[1] >= 0})
    published = (seqs[-1] - seqs[0] + 1) if seqs else 0
    span_s = (t1_ns - t0_ns) / 1e9
    return {
        "frames_published": published,
        "detections": len(det_w),
        "poses": sum(1 for v in vo if t0_ns <= v[0] < t1_ns),
        "valid_poses": sum(1 for v in vo if t0_ns <= v[0] < t1_ns and v[2]),
        "odometry": len(e2e),
        "dropped_frac": 1.0 - len(e2e) / published if published else float("nan"),
        "delivered_hz": len(e2e) / span_s,
        "e2e_ms": _stats_ms(e2e),
        "detections_age_ms": _stats_ms([(d[2] - d[0]) / 1e6 for d in det_w]),
        "pose_age_ms": _stats_ms([(v[1] - v[0]) / 1e6 for v in vo if t0_ns <= v[0] < t1_ns]),
        "time_usec_err_us": {
            "p50": _pct(np.abs(err_us), 50),
            "max": float(np.max(np.abs(err_us))) if err_us else float("nan"),
        },
        "tags_per_frame": float(np.mean([d[3] for d in det_w])) if det_w else float("nan"),
    }


def _health_summary(h: dict[str, dict[str, Any]], before: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Each service's state, latency p50s (its own rings) and counters counted during the window."""
    keep = {
        "detector": ("detect", "process", "age"),
        "estimator-main": ("estimate", "age"),
        "px4bridge": ("e2e",),
        "camera": ("encode_publish",),
    }
    out: dict[str, Any] = {}
    for src, names in keep.items():
        m = h.get(src)
        if m is None:
            continue
        lat = {n: round(m["latency_ms"][n]["p50"], 3) for n in names if n in m["latency_ms"]}
        base = before.get(src, {}).get("counters", {})
        counters = {
            k: v - base.get(k, 0)
            for k, v in m["counters"].items()
            if k.startswith(
                ("dropped", "vo_dropped", "late_frames", "bad_input", "vo_sent_unsynced", "skipped")
            )
            and v - base.get(k, 0)
        }
        out[src] = {"state": m["state"], "p50_ms": lat, "counters": counters}
    return out


def _wait(pred: Any, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.1)
    return False


@dataclass(frozen=True)
class RunSpec:
    """One measured run: offered rate (0: 1.5 x the bare rate), estimator, how it is deployed.

    ``rate_of``: offer 1.5 x the rate at which the run of that label (a run before this one)
    handled frames (its Detections per second), not 1.5 x the bare rate: a stack pinned to one
    core handles about a third of the bare rate, and a camera offering 1.5 x the bare rate
    spends up to a fifth of that core on frames the detector then skips (measured: 0.93 ms x
    169 Hz), so that run measures the camera's surplus too; this one, the rate the stack
    sustains when offered a little more than it takes.

    ``mode``: ``separate`` (camera, detector, estimator, px4bridge: four processes), ``direct``
    or ``zenoh`` (the four in one ``tagvio run group`` process with that delivery).
    ``pin``: every process of the run (and the router) on core 0 (:data:`PINNED`), the bare detector too.
    ``shm``: frames from Zenoh shared memory (the default); False: copied (TAGVIO_ZENOH_SHM=0).
    """

    label: str
    rate_hz: float
    estimator: str = "multitag"
    mode: str = "separate"
    pin: bool = False
    shm: bool = True
    rate_of: str = ""


PIPELINE = ("detector", "estimator", "px4bridge", "camera")
PINNED = {0}
"""The core of the pinned runs (``--core``)."""


def _member_args(stack: BenchStack, spec: RunSpec, offered: float, frames: Path) -> dict[str, list[str]]:
    """Each service's ``tagvio run`` arguments in one run (the same alone and in a group); the
    camera plays the images of ``frames``."""
    return {
        "detector": ["detector", "--map", str(MAP)],
        "estimator": ["estimator", "--map", str(MAP), "--estimator", spec.estimator],
        "px4bridge": ["px4bridge", "--connection", f"udpin:127.0.0.1:{stack.bridge_port}"],
        "camera": [
            *("camera", "--source", "images", "--path", str(frames)),
            *("--set", f"rate_hz={offered}", "--set", "on_end=loop"),
        ],
    }


def _start_run(stack: BenchStack, lis: Listener, spec: RunSpec, offered: float, frames: Path) -> list[str]:
    """Start the run's processes (camera last when separate; playing ``frames``); their names."""
    args = _member_args(stack, spec, offered, frames)
    cpus = PINNED if spec.pin else None
    env = {} if spec.shm else {"TAGVIO_ZENOH_SHM": "0"}
    if spec.mode == "separate":
        since = time.time_ns()
        for name in PIPELINE[:3]:
            stack.start(name, *args[name], cpus=cpus, env=env)
        _wait(lambda: lis.healthy_since(("detector", "estimator-main", "px4bridge"), since), 60.0)
        time.sleep(0.5)  # every subscription declared before the first frame
        stack.start("camera", *args["camera"], cpus=cpus, env=env)
        return list(PIPELINE)
    group = ["group", "--delivery", spec.mode]
    for name in PIPELINE:
        group += ["--", *args[name]]
    stack.start("onboard", *group, cpus=cpus, env=env)
    return ["onboard"]


def _measure(stack: BenchStack, lis: Listener, px4: MiniPX4, seconds: float) -> dict[str, Any]:
    """One window: what arrived, the CPU each process used, the Health counters before and after."""
    load = os.getloadavg()
    lis.take()
    px4.take()
    with lis.lock:
        health0 = dict(lis.health)
    cpu0 = stack.cpu_s()
    t0 = time.time_ns()
    time.sleep(seconds)
    t1 = time.time_ns()
    cpu1 = stack.cpu_s()
    time.sleep(1.0)  # the last frames of the window reach the end
    det, vo = lis.take()
    res = analyse(det, vo, px4.take(), t0, t1)
    cpu_s = {n: cpu1[n] - cpu0[n] for n in cpu1 if n in cpu0}
    # cores the run's processes and the router kept busy: 1.0 pinned = CPU-bound, nothing waits
    res["cpu_cores_used"] = sum(cpu_s.values()) / ((t1 - t0) / 1e9)
    with lis.lock:
        res["health"] = _health_summary(lis.health, health0)
    res["loadavg"] = [round(x, 2) for x in load]
    res["cpu_s"] = cpu_s
    return res


def _cpu_per_frame(res: dict[str, Any], names: list[str]) -> None:
    """CPU ms per frame of each process (by the frames it handled) and summed over the run's
    processes per frame the detector handled (``onboard_cpu_ms_per_frame``)."""
    per = {
        "camera": res["frames_published"],
        "detector": res["detections"],
        "estimator": res["poses"],
        "px4bridge": res["odometry"],
        "onboard": res["detections"],
        "router": res["frames_published"],
    }
    cpu = res.pop("cpu_s")
    res["cpu_ms_per_frame"] = {n: round(1e3 * cpu[n] / k, 3) for n, k in per.items() if k and n in cpu}
    frames = res["detections"]  # frames the detector handled (a skipped one costs little)
    res["onboard_cpu_ms_per_frame"] = (
        1e3 * sum(cpu[n] for n in names if n in cpu) / frames if frames else np.nan
    )


def _bare_refs(frames: list[np.ndarray], spec: RunSpec) -> tuple[float, float, dict[str, float]]:
    """The run's references, measured just before it: bare wall and CPU ms p50 back to back, and
    for a paced run the same at its rate (``bare_paced_*``; :func:`bare_pacing` says why)."""
    cpus = PINNED if spec.pin else None
    bare, bare_cpu = bare_ms(frames, 2.0, cpus=cpus)
    if spec.rate_hz <= 0:
        return float(np.median(bare)), float(np.median(bare_cpu)), {}
    pb, pb_cpu = bare_ms(frames, 3.0, cpus=cpus, wait=paced(spec.rate_hz))
    return (
        float(np.median(bare)),
        float(np.median(bare_cpu)),
        {"bare_paced_ms_p50": float(np.median(pb)), "bare_paced_cpu_ms_p50": float(np.median(pb_cpu))},
    )


def _mean_refs(
    before: tuple[float, float, dict[str, float]], after: tuple[float, float, dict[str, float]]
) -> tuple[float, float, dict[str, float]]:
    """The mean of the references measured before and after a run (the VM's speed drifts by up
    to 1.4x within seconds: one taken before a 20 s run alone can be off by that much)."""
    return (
        (before[0] + after[0]) / 2.0,
        (before[1] + after[1]) / 2.0,
        {k: (v + after[2][k]) / 2.0 for k, v in before[2].items()},
    )


def one_run(
    work: Path,
    frames: list[np.ndarray],
    stack: BenchStack,
    lis: Listener,
    px4: MiniPX4,
    spec: RunSpec,
    seconds: float,
    warm_s: float,
    handled_hz: float = 0.0,
) -> dict[str, Any]:
    """Start a run's processes, measure one window, stop them; the run's figures.

    ``handled_hz``: the frames per second the run named by ``spec.rate_of`` handled (1.5 x that
    is offered).
    """
    before = _bare_refs(frames, spec)
    offered = spec.rate_hz if spec.rate_hz > 0 else round(1.5 * (handled_hz or 1e3 / before[0]))
    folder = frames_for_rate(work, len(frames), offered)
    stack.pin_router(PINNED if spec.pin else None)
    px4.take()  # the previous run's last ODOMETRY must not count as this run's first
    names = _start_run(stack, lis, spec, offered, folder)
    try:
        ok = _wait(lambda: bool(px4.odometry), 40.0)  # first pose through
        time.sleep(warm_s)
        res = _measure(stack, lis, px4, seconds)
        res["exited"] = stack.exited()
        for name in res["exited"]:  # why a process of the run died: the end of its log
            res.setdefault("exited_log", {})[name] = (work / f"{name}.log").read_text()[-1500:]
    finally:
        for name in reversed(names):
            stack.stop(name)
        stack.pin_router(None)
    _cpu_per_frame(res, names)
    after = _bare_refs(frames, spec)
    bare_p50, bare_cpu_p50, res_paced = _mean_refs(before, after)
    bare_hz = 1e3 / bare_p50
    det_cpu = res["cpu_ms_per_frame"].get("detector", np.nan)
    res.update(
        bare_ms_p50_before=before[0],
        bare_ms_p50_after=after[0],
        label=spec.label,
        mode=spec.mode,
        pinned=spec.pin,
        shm=spec.shm,
        rate_hz=offered,
        estimator=spec.estimator,
        started=ok,
        seconds=seconds,
        bare_ms_p50=bare_p50,
        bare_hz=bare_hz,
        bare_cpu_ms_p50=bare_cpu_p50,
        throughput_ratio=res["delivered_hz"] / min(offered, bare_hz),
        saturated_ratio=res["delivered_hz"] / bare_hz,
        e2e_p50_over_bare=res["e2e_ms"]["p50"] / bare_p50,
        detector_cpu_over_bare_cpu=det_cpu / bare_cpu_p50,
        onboard_cpu_over_bare_cpu=res["onboard_cpu_ms_per_frame"] / bare_cpu_p50,
        **res_paced,
    )
    if res_paced:
        res["e2e_p50_over_bare_paced"] = res["e2e_ms"]["p50"] / res["bare_paced_ms_p50"]
        res["onboard_cpu_over_bare_paced_cpu"] = (
            res["onboard_cpu_ms_per_frame"] / res["bare_paced_cpu_ms_p50"]
        )
    print(
        f"   {spec.label}: e2e p50 {res['e2e_ms']['p50']:.1f} ms, delivered {res['delivered_hz']:.1f} Hz, "
        f"dropped {res['dropped_frac']:.3f}, load {res['loadavg'][0]:.1f}",
        file=sys.stderr,
        flush=True,
    )
    return res


def _idle_cpu(stack: BenchStack, lis: Listener) -> dict[str, float]:
    """CPU % of detector, estimator and px4bridge with no frames (started for this, then stopped)."""
    stack.start("px4bridge", "px4bridge", "--connection", f"udpin:127.0.0.1:{stack.bridge_port}")
    stack.start("detector", "detector", "--map", str(MAP))
    stack.start("estimator", "estimator", "--map", str(MAP))
    try:
        # only once every service is up (imports done, first Health out)
        _wait(lambda: all(w in lis.health for w in ("detector", "estimator-main", "px4bridge")), 60.0)
        time.sleep(1.5)
        c0, w0 = stack.cpu_s(), time.monotonic()
        time.sleep(3.0)
        c1, w1 = stack.cpu_s(), time.monotonic()
    finally:
        for name in ("estimator", "detector", "px4bridge"):
            stack.stop(name)
    return {n: round(100 * (c1[n] - c0[n]) / (w1 - w0), 2) for n in c1 if n in c0 and n != "router"}


def run_pipeline(
    runs: list[RunSpec],
    seconds: float,
    warm_s: float,
    n_frames: int,
    profile_dir: Path | None = None,
) -> dict[str, Any]:
    """Run the live pipeline once per RunSpec, each with its processes started afresh."""
    from tagvio.bus import Bus
    from tagvio.service import settle_heap

    out: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="tagvio-bench-") as tmp:
        work = Path(tmp)
        frames = prepare_frames(work / "frames", n_frames)
        hot = hot_path(frames, 50 if n_frames < 20 else 200)
        pacing = bare_pacing(frames)
        # the bench's own full collections (26-37 ms with the GIL held) would stamp arrivals late
        settle_heap()
        stack = BenchStack(work, profile_dir)
        old = os.environ.get("TAGVIO_ZENOH_CONNECT")
        os.environ["TAGVIO_ZENOH_CONNECT"] = stack.endpoint
        try:
            with MiniPX4(stack.bridge_port) as px4, Bus("bench-pipeline") as bus:
                lis = Listener(bus)
                idle_cpu_pct = _idle_cpu(stack, lis)
                for spec in runs:
                    took = next(
                        (r["detections"] / r["seconds"] for r in out if r["label"] == spec.rate_of), 0.0
                    )
                    out.append(one_run(work, frames, stack, lis, px4, spec, seconds, warm_s, took))
        finally:
            stack.close()
            if old is None:
                os.environ.pop("TAGVIO_ZENOH_CONNECT", None)
            else:
                os.environ["TAGVIO_ZENOH_CONNECT"] = old
    return {"runs": out, "idle_cpu_pct": idle_cpu_pct, "hot_path": hot, "bare_pacing": pacing}


QUICK_RUNS = [
    RunSpec("20 Hz", 20.0),
    RunSpec("20 Hz copy", 20.0, shm=False),
    RunSpec("20 Hz composed", 20.0, mode="direct"),
    RunSpec("20 Hz composed zenoh", 20.0, mode="zenoh"),
    RunSpec("max composed", 0.0, mode="direct"),
    RunSpec("max 1 core", 0.0, pin=True),
    RunSpec("1 core, 1.5 x its rate", 0.0, pin=True, rate_of="max 1 core"),
    RunSpec("max 1 core composed", 0.0, mode="direct", pin=True),
    RunSpec("1 core, 1.5 x its rate, composed", 0.0, mode="direct", pin=True, rate_of="max 1 core composed"),
]
FULL_RUNS = [
    RunSpec("20 Hz", 20.0),
    RunSpec("20 Hz copy", 20.0, shm=False),
    RunSpec("60 Hz", 60.0),
    RunSpec("max", 0.0),
    RunSpec("20 Hz iqr+fir", 20.0, "iqr+fir"),
    RunSpec("20 Hz composed", 20.0, mode="direct"),
    RunSpec("20 Hz composed zenoh", 20.0, mode="zenoh"),
    RunSpec("max composed", 0.0, mode="direct"),
    RunSpec("max 1 core", 0.0, pin=True),
    RunSpec("1 core, 1.5 x its rate", 0.0, pin=True, rate_of="max 1 core"),
    RunSpec("max 1 core composed", 0.0, mode="direct", pin=True),
    RunSpec("1 core, 1.5 x its rate, composed", 0.0, mode="direct", pin=True, rate_of="max 1 core composed"),
]


def _first(runs: list[dict[str, Any]], label: str) -> dict[str, Any] | None:
    return next((r for r in runs if r["label"] == label), None)


def summary(out: dict[str, Any]) -> None:
    """The issue's figures at the top level of the section (in place; keys in bench/README.md).

    Old keys (the 20 Hz separate run: ``e2e_ms``, ``dropped_frac``, ...) are kept.
    """
    runs = out["runs"]
    head = runs[0]
    out.update(
        rate_hz=head["rate_hz"],
        e2e_ms={k: head["e2e_ms"][k] for k in ("p50", "p99", "max")},
        dropped_frac=head["dropped_frac"],
        throughput_ratio=head["throughput_ratio"],
        bare_ms_p50=head["bare_ms_p50"],
        loadavg=head["loadavg"],
        detector_cpu_over_bare_cpu=head["detector_cpu_over_bare_cpu"],
        separate_cpu_over_bare_cpu=head["onboard_cpu_over_bare_cpu"],
    )
    if "bare_paced_ms_p50" in head:
        out.update(
            bare_paced_ms_p50=head["bare_paced_ms_p50"],
            separate_cpu_over_bare_paced_cpu=head["onboard_cpu_over_bare_paced_cpu"],
        )
    pairs = {
        "saturated_throughput_ratio": ("max", "saturated_ratio"),
        "composed_saturated_throughput_ratio": ("max composed", "saturated_ratio"),
        "composed_cpu_over_bare_cpu": ("20 Hz composed", "onboard_cpu_over_bare_cpu"),
        "composed_cpu_over_bare_paced_cpu": ("20 Hz composed", "onboard_cpu_over_bare_paced_cpu"),
        "composed_bare_paced_ms_p50": ("20 Hz composed", "bare_paced_ms_p50"),
        "one_core_rate_over_bare": ("max 1 core", "saturated_ratio"),
        "copy_cpu_over_bare_cpu": ("20 Hz copy", "onboard_cpu_over_bare_cpu"),
        "composed_one_core_rate_over_bare": ("max 1 core composed", "saturated_ratio"),
        "one_core_sustained_rate_over_bare": ("1 core, 1.5 x its rate", "saturated_ratio"),
        "composed_one_core_sustained_rate_over_bare": ("1 core, 1.5 x its rate, composed", "saturated_ratio"),
    }
    for key, (label, field_name) in pairs.items():
        r = _first(runs, label)
        if r is not None:
            out[key] = r[field_name]
    for label, key in (
        ("20 Hz composed", "composed_e2e_ms"),
        ("20 Hz composed zenoh", "composed_zenoh_e2e_ms"),
        ("20 Hz copy", "copy_e2e_ms"),
    ):
        r = _first(runs, label)
        if r is not None:
            out[key] = {k: r["e2e_ms"][k] for k in ("p50", "p99", "max")}


def run(quick: bool) -> dict[str, Any]:
    """The pipeline section: every run in ``runs``, the issue's figures at the top (summary)."""
    if quick:
        out = run_pipeline(QUICK_RUNS, seconds=6.0, warm_s=1.5, n_frames=12)
    else:
        out = run_pipeline(FULL_RUNS, seconds=20.0, warm_s=3.0, n_frames=24)
    summary(out)
    return out


def _run_lines(runs: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| run | mode | estimator | rate Hz | tags | e2e p50 ms | p99 | max | det age p50 | pose age p50 | "
        "dropped | delivered Hz | thr ratio | bare ms | load |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in runs:
        mode = (
            r.get("mode", "separate")
            + (", one core" if r.get("pinned") else "")
            + ("" if r.get("shm", True) else ", copy")
        )
        lines.append(
            f"| {r['label']} | {mode} | {r['estimator']} | {r['rate_hz']:g} | {r['tags_per_frame']:.1f} | "
            f"{r['e2e_ms']['p50']:.2f} | {r['e2e_ms']['p99']:.2f} | {r['e2e_ms']['max']:.2f} | "
            f"{r['detections_age_ms']['p50']:.2f} | {r['pose_age_ms']['p50']:.2f} | {r['dropped_frac']:.3f} | "
            f"{r['delivered_hz']:.1f} | {r['throughput_ratio']:.2f} | {r['bare_ms_p50']:.2f} | {r['loadavg'][0]:.1f} |"
        )
    return lines


def _cpu_lines(runs: list[dict[str, Any]]) -> list[str]:
    names = ("camera", "detector", "estimator", "px4bridge", "onboard", "router")
    lines = [
        "",
        "CPU ms per frame (all threads of each process, over the window) vs bare pupil-apriltags thread CPU;",
        "'onboard' = the group process; 'sum' = camera + detector + estimator + px4bridge (or the group):",
        "| run | bare | " + " | ".join(names) + " | sum | sum / bare | cores used |",
        "|---|---:|" + "---:|" * (len(names) + 3),
    ]
    nan = float("nan")
    for r in runs:
        c = r.get("cpu_ms_per_frame", {})
        lines.append(
            f"| {r['label']} | {r.get('bare_cpu_ms_p50', nan):.2f} | "
            + " | ".join(f"{c[n]:.2f}" if n in c else "" for n in names)
            + f" | {r.get('onboard_cpu_ms_per_frame', nan):.2f} | {r.get('onboard_cpu_over_bare_cpu', nan):.3f}"
            + f" | {r.get('cpu_cores_used', nan):.2f} |"
        )
    return lines


def _hot_lines(hp: dict[str, Any]) -> list[str]:
    lines = [
        "",
        f"per-frame steps in one process ({hp['detections_tags']} tags; thread CPU us, wall us):",
        "| step | CPU us | wall us |",
        "|---|---:|---:|",
    ]
    for k, v in hp.items():
        if isinstance(v, dict):
            lines.append(f"| {k} | {v['cpu_us']:.0f} | {v['wall_us']:.0f} |")
    lines.append(
        f"Detections {hp['detections_bytes']} B, VisionPose {hp['vision_pose_bytes']} B; "
        f"core/bare CPU {hp['core_detect']['cpu_us'] / hp['bare_detect']['cpu_us']:.3f}"
    )
    if "separate_sum_us" in hp:
        lines.append(
            f"hot path sum, CPU: separate {hp['separate_sum_us']:.0f} us ({hp['separate_over_bare']:.2f} x bare), "
            f"composed direct {hp['direct_sum_us']:.0f} us ({hp['direct_over_bare']:.2f} x bare; goal <= 1.25)"
        )
    return lines


def _goal_lines(res: dict[str, Any]) -> list[str]:
    b = res["bare_ms_p50"]
    p50, p99 = res["e2e_ms"]["p50"], res["e2e_ms"]["p99"]
    lines = [
        f"goals at {res['rate_hz']:g} Hz, separate: e2e p50 {p50:.2f} ms vs 1.5 x bare + 2 = {1.5 * b + 2:.2f} ms; "
        f"p99 {p99:.2f} vs 2 x p50 = {2 * p50:.2f} ms; dropped {res['dropped_frac']:.3f} (goal 0)"
    ]
    ce = res.get("composed_e2e_ms")
    if ce:
        lines.append(
            f"composed: e2e p50 {ce['p50']:.2f} ms vs 1.15 x bare + 2 = {1.15 * b + 2:.2f} ms; "
            f"p99 {ce['p99']:.2f} vs 2 x p50 = {2 * ce['p50']:.2f} ms"
        )
    bp, cbp = res.get("bare_paced_ms_p50"), res.get("composed_bare_paced_ms_p50")
    if bp:
        lines.append(
            f"against the bare detector at {res['rate_hz']:g} Hz ({bp:.2f} ms; bare_pacing): separate p50 "
            f"{p50:.2f} vs 1.5 x + 2 = {1.5 * bp + 2:.2f} ms"
            + (
                f"; composed p50 {ce['p50']:.2f} vs 1.15 x + 2 = {1.15 * cbp + 2:.2f} ms"
                if ce and cbp
                else ""
            )
        )
    goals = (
        ("saturated_throughput_ratio", "saturated pipeline throughput / bare detector throughput", ">= 0.8"),
        ("composed_saturated_throughput_ratio", "the same, composed", ">= 0.9"),
        ("separate_cpu_over_bare_cpu", "onboard CPU per frame / bare, separate", "<= 1.3"),
        ("composed_cpu_over_bare_cpu", "onboard CPU per frame / bare, composed", "<= 1.3"),
        (
            "separate_cpu_over_bare_paced_cpu",
            "onboard CPU per frame / bare at the same rate, separate",
            "<= 1.3",
        ),
        (
            "composed_cpu_over_bare_paced_cpu",
            "onboard CPU per frame / bare at the same rate, composed",
            "<= 1.3",
        ),
        (
            "one_core_rate_over_bare",
            "one core, offered 1.5 x bare: delivered / bare's rate, separate",
            ">= 0.8",
        ),
        ("composed_one_core_rate_over_bare", "the same, composed", ">= 0.8"),
        (
            "one_core_sustained_rate_over_bare",
            "one core, offered 1.5 x what it took: delivered / bare, separate",
            ">= 0.8",
        ),
        ("composed_one_core_sustained_rate_over_bare", "the same, composed", ">= 0.8"),
    )
    for key, what, goal in goals:
        if key in res:
            lines.append(f"{what}: {res[key]:.2f} (goal {goal})")
    return lines


def table(res: dict[str, Any]) -> list[str]:
    """Markdown table of the runs, the CPU table, the hot path, then the goals."""
    lines = _run_lines(res["runs"]) + _cpu_lines(res["runs"])
    if res.get("hot_path"):
        lines += _hot_lines(res["hot_path"])
    if "bare_pacing" in res:
        bp = res["bare_pacing"]
        lines.append(
            f"bare detect CPU ms p50: back to back {bp['back_to_back']:.2f}, at 20 Hz {bp['paced_20hz']:.2f} "
            f"({bp['paced_over_back_to_back']:.2f} x), after a 40 ms spin {bp['spin_40ms']:.2f}"
        )
    if "idle_cpu_pct" in res:
        lines.append(
            "idle CPU % (no frames flowing): "
            + ", ".join(f"{k} {v:g}" for k, v in res["idle_cpu_pct"].items())
        )
    return lines + _goal_lines(res)


def _print_profiles(folder: Path, top: int = 25) -> None:
    import pstats

    for f in sorted(folder.glob("*.prof")):
        print(f"\n===== {f.stem} (cumulative, top {top})")
        pstats.Stats(str(f)).sort_stats("cumulative").print_stats(top)
        print(f"===== {f.stem} (tottime, top {top})")
        pstats.Stats(str(f)).sort_stats("tottime").print_stats(top)


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m bench.bench_pipeline")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--profile", help="folder for cProfile output of each service (one 20 Hz run)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--run", action="append", help="only the full runs of this label (repeat; --seconds each)"
    )
    ap.add_argument("--core", type=int, default=0, help="the core of the pinned runs (default 0)")
    a = ap.parse_args()
    PINNED = {a.core}
    if a.run:
        unknown = set(a.run) - {s.label for s in FULL_RUNS}
        if unknown:
            ap.error(f"no run {sorted(unknown)}; runs: {[s.label for s in FULL_RUNS]}")
        r = run_pipeline([s for s in FULL_RUNS if s.label in a.run], a.seconds, 3.0, 24)
        summary(r)
        print("\n".join(table(r)))
    elif a.profile:
        pdir = Path(a.profile).resolve()
        pdir.mkdir(parents=True, exist_ok=True)
        r = run_pipeline([RunSpec("20 Hz", 20.0)], a.seconds, 3.0, 24, profile_dir=pdir)
        r.update(
            {
                k: r["runs"][0][k]
                for k in ("rate_hz", "e2e_ms", "dropped_frac", "throughput_ratio", "bare_ms_p50")
            }
        )
        print("\n".join(table(r)))
        _print_profiles(pdir)
    else:
        r = run(a.quick)
        print("\n".join(table(r)))
    if a.json:
        print(json.dumps(r, indent=1))
