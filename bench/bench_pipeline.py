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
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tagvio.geometry import transform

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "configs" / "maps" / "seed-737.yaml"
CAM720 = REPO / "configs" / "cameras" / "qr01-picam.yaml"
AP_OFFSET_NS = -37_000_000_000
"""The tiny autopilot's clock = UNIX - 37 s (like the px4bridge live test)."""
MATCH_NS = 5_000_000


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


def loop_poses(n: int) -> list[np.ndarray]:
    """T_WC of ``n`` views along a closed loop over the seed map (1.2 m up, 0.35 m radius, 10 deg
    tilt, yaw swinging): consecutive views, the last one included, are ~10 cm apart, as a
    camera moving at 2 m/s at 20 Hz sees them. The estimators' jump gate holds a pose that
    jumps further than 0.3 m, so a stream of unrelated views would publish almost nothing."""
    poses = []
    for k in range(n):
        a = 2.0 * np.pi * k / n
        yaw = 0.4 * np.sin(a)
        R = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0] @ cv2.Rodrigues(np.radians([10.0, 0.0, 0.0]))[0]
        poses.append(transform(R, [2.45 + 0.35 * np.cos(a), 1.7 + 0.35 * np.sin(a), -1.2]))
    return poses


def prepare_frames(folder: Path, n: int) -> list[np.ndarray]:
    """Render ``n`` 720x480 frames of the seed map along :func:`loop_poses` as PGM files."""
    from tagvio.camera_model import load_camera
    from tagvio.render import Effects, Renderer
    from tagvio.tagmap import load_map

    r = Renderer(load_map(MAP), load_camera(CAM720), Effects(noise_sigma=2.0), seed=5)
    frames = [r.render(T) for T in loop_poses(n)]
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i:03d}.pgm"), img)
    return frames


def bare_ms(frames: list[np.ndarray], seconds: float) -> tuple[list[float], list[float]]:
    """Bare pupil-apriltags per-frame wall and thread-CPU ms (default detector config) for ~``seconds``."""
    from bench.bench_detector import _bare, _dispose_pupil
    from services.detector.config import Config

    det = _bare(Config())
    out: list[float] = []
    cpu: list[float] = []
    try:
        for img in frames[:3]:
            det.detect(img)
        end = time.monotonic() + seconds
        while time.monotonic() < end or len(out) < len(frames):
            for img in frames:
                c0 = time.thread_time()
                t0 = time.perf_counter()
                det.detect(img)
                out.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.thread_time() - c0) * 1e3)
    finally:
        _dispose_pupil(det)
    return out, cpu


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
    VisionPose encode/decode, the estimator update (multitag), the bridge's ODOMETRY.
    """
    import zenoh

    from bench.bench_detector import _bare, _dispose_pupil
    from services.camera.core import FrameEncoder
    from services.detector.config import Config
    from services.detector.core import DetectorCore, frame_to_gray
    from services.estimator.factory import make_estimator
    from services.px4bridge.config import Config as BridgeConfig
    from services.px4bridge.core import BridgeCore
    from tagvio import wire
    from tagvio.camera_model import load_camera
    from tagvio.clock import WallClock
    from tagvio.tagmap import load_map
    from tagvio.vehicle import load_vehicle

    cam = load_camera(CAM720)
    tag_map = load_map(MAP)
    img = frames[0]
    enc = FrameEncoder("down", "mono8", False, 90)
    fmsg = enc.encode(img, stamp_ns=time.time_ns(), seq=1, source="camera")
    fbytes = wire.encode(fmsg)
    z = zenoh.ZBytes(fbytes)
    fdec = wire.decode(fbytes, "tagvio.Frame/1")
    gray = frame_to_gray(fdec)
    core = DetectorCore(Config(), tag_map, cam)
    bare = _bare(Config())
    est = make_estimator("multitag", tag_map, load_vehicle("qr01").T_BC, cam)
    out: dict[str, Any] = {}
    try:
        out["frame_encode"] = _med_us(lambda: enc.encode(img, stamp_ns=1, seq=1, source="camera"), n)
        out["frame_wire_encode_checked"] = _med_us(lambda: wire.encode(fmsg), n)
        out["frame_wire_encode_unchecked"] = _med_us(lambda: wire.encode(fmsg, check=False), n)
        out["zbytes_to_bytes"] = _med_us(z.to_bytes, n)
        out["frame_wire_decode"] = _med_us(lambda: wire.decode(fbytes, "tagvio.Frame/1"), n)
        out["frame_to_gray"] = _med_us(lambda: frame_to_gray(fdec), n)
        buf = np.empty_like(gray)
        out["image_copy"] = _med_us(lambda: np.copyto(buf, gray), n)
        nd = max(5, n // 20)
        out["bare_detect"] = _med_us(lambda: bare.detect(gray), nd)
        out["core_detect"] = _med_us(lambda: core.detect(gray, stamp_ns=fmsg["stamp_ns"]), nd)
        det = core.detect(gray, stamp_ns=fmsg["stamp_ns"], seq=1, frame_seq=1, camera_name="down")
        raw = core.detect_raw(gray)
        out["core_assemble"] = _med_us(
            lambda: core.assemble(raw, width=gray.shape[1], height=gray.shape[0], stamp_ns=fmsg["stamp_ns"]),
            nd,
        )
        dbytes = wire.encode(det)
        out["detections_tags"] = len(det["tags"])
        out["detections_bytes"] = len(dbytes)
        out["detections_encode_checked"] = _med_us(lambda: wire.encode(det), n)
        out["detections_encode_unchecked"] = _med_us(lambda: wire.encode(det, check=False), n)
        out["detections_decode"] = _med_us(lambda: wire.decode(dbytes, "tagvio.Detections/1"), n)
        ddec = wire.decode(dbytes, "tagvio.Detections/1")
        out["estimate_multitag"] = _med_us(lambda: est.update(ddec, None), nd)
        vo = est.update(ddec, None)
        vo.update(seq=1, source="estimator-main")
        vbytes = wire.encode(vo)
        out["vision_pose_bytes"] = len(vbytes)
        out["vision_pose_encode_checked"] = _med_us(lambda: wire.encode(vo), n)
        out["vision_pose_encode_unchecked"] = _med_us(lambda: wire.encode(vo, check=False), n)
        out["vision_pose_decode"] = _med_us(lambda: wire.decode(vbytes, "tagvio.VisionPose/1"), n)
        # timesync_wait_s 0: send at once, unsynced (UNIX stamps: the same encoding work as mapped)
        bridge = BridgeCore(BridgeConfig(timesync_wait_s=0.0), WallClock())
        vdec = wire.decode(vbytes, "tagvio.VisionPose/1")
        from pymavlink.dialects.v20 import common as mavlink

        ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        hb = ap.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY
        ).pack(ap)
        bridge.receive(hb)  # bound and linked

        def odometry() -> None:
            vdec["stamp_ns"] = time.time_ns()  # each call a new pose
            if not bridge.on_vision_pose(vdec):
                raise RuntimeError("bridge dropped the pose")

        out["bridge_vision_pose_to_odometry"] = _med_us(odometry, n)
    finally:
        core.close()
        _dispose_pupil(bare)
    return out


class Stack:
    """The router and the services of one pipeline, as child processes."""

    def __init__(self, workdir: Path, profile_dir: Path | None = None) -> None:
        self.workdir = workdir
        self.profile_dir = profile_dir
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.bridge_port = _free_port(socket.SOCK_DGRAM)
        self.env = {
            **os.environ,
            "TAGVIO_ZENOH_CONNECT": self.endpoint,
            "PYTHONUNBUFFERED": "1",
            "TAGVIO_LOG": "WARNING",
        }
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str) -> None:
        """Start ``tagvio run <args>`` as ``name`` (under cProfile when profiling)."""
        py = [sys.executable]
        if self.profile_dir is not None and name != "router":
            py += ["-m", "cProfile", "-o", str(self.profile_dir / f"{name}.prof")]
        log = open(self.workdir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        self.procs[name] = subprocess.Popen(
            [*py, "-m", "apps.cli", "run", *args], env=self.env, cwd=REPO, stdout=log, stderr=log
        )
        log.close()

    def stop(self, name: str) -> None:
        """SIGTERM one process, SIGKILL after 8 s."""
        p = self.procs.pop(name, None)
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
        try:
            p.wait(timeout=8)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)

    def stop_all(self) -> None:
        """Stop everything, the router last."""
        for name in [n for n in self.procs if n != "router"]:
            self.stop(name)
        self.stop("router")

    def cpu_s(self) -> dict[str, float]:
        """CPU seconds (user + system, all threads) used so far by each service process."""
        import psutil

        out = {}
        for n, p in self.procs.items():
            with contextlib.suppress(psutil.Error):
                t = psutil.Process(p.pid).cpu_times()
                out[n] = t.user + t.system
        return out

    def alive(self) -> dict[str, int | None]:
        """Exit code of each process (None = running)."""
        return {n: p.poll() for n, p in self.procs.items()}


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


def run_pipeline(
    rates: list[tuple[str, float, str]],
    seconds: float,
    warm_s: float,
    n_frames: int,
    profile_dir: Path | None = None,
) -> dict[str, Any]:
    """Run the live pipeline for each (label, rate_hz or 0 for 'max', estimator method)."""
    from tagvio.bus import Bus

    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="tagvio-bench-") as tmp:
        work = Path(tmp)
        frames = prepare_frames(work / "frames", n_frames)
        hot = hot_path(frames, 50 if n_frames < 20 else 200)
        stack = Stack(work, profile_dir)
        old = os.environ.get("TAGVIO_ZENOH_CONNECT")
        os.environ["TAGVIO_ZENOH_CONNECT"] = stack.endpoint
        try:
            stack.start("router", "router", "--listen", stack.endpoint)
            time.sleep(1.0)
            with MiniPX4(stack.bridge_port) as px4, Bus("bench-pipeline") as bus:
                lis = Listener(bus)
                stack.start("px4bridge", "px4bridge", "--connection", f"udpin:127.0.0.1:{stack.bridge_port}")
                stack.start("detector", "detector", "--map", str(MAP))
                method = rates[0][2]
                stack.start("estimator", "estimator", "--map", str(MAP), "--estimator", method)
                # idle CPU only once every service is up (imports done, first Health out)
                want = ("detector", "estimator-main", "px4bridge")
                _wait(lambda: all(w in lis.health for w in want), 60.0)
                time.sleep(1.5)
                c0, w0 = stack.cpu_s(), time.monotonic()
                time.sleep(3.0)
                c1, w1 = stack.cpu_s(), time.monotonic()
                idle_cpu_pct = {n: round(100 * (c1[n] - c0[n]) / (w1 - w0), 2) for n in c1 if n in c0}
                for label, rate, est in rates:
                    if est != method:
                        stack.stop("estimator")
                        stack.start("estimator", "estimator", "--map", str(MAP), "--estimator", est)
                        method = est
                    bare, bare_cpu = bare_ms(frames, 2.0)
                    bare_p50 = float(np.median(bare))
                    bare_cpu_p50 = float(np.median(bare_cpu))
                    bare_hz = 1e3 / bare_p50
                    offered = rate if rate > 0 else round(1.5 * bare_hz)
                    px4.take()
                    stack.start(
                        "camera",
                        "camera",
                        "--source",
                        "images",
                        "--path",
                        str(work / "frames"),
                        "--set",
                        f"rate_hz={offered}",
                        "--set",
                        "on_end=loop",
                    )
                    ok = _wait(lambda: bool(px4.odometry), 40.0)  # first pose through
                    time.sleep(warm_s)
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
                    odo = px4.take()
                    res = analyse(det, vo, odo, t0, t1)
                    per = {
                        "camera": res["frames_published"],
                        "detector": res["detections"],
                        "estimator": res["poses"],
                        "px4bridge": res["odometry"],
                    }
                    res["cpu_ms_per_frame"] = {
                        n: round(1e3 * (cpu1[n] - cpu0[n]) / k, 3)
                        for n, k in per.items()
                        if k and n in cpu0 and n in cpu1
                    }
                    res["detector_cpu_over_bare_cpu"] = (
                        res["cpu_ms_per_frame"].get("detector", np.nan) / bare_cpu_p50
                    )
                    with lis.lock:
                        health = _health_summary(lis.health, health0)
                    stack.stop("camera")
                    res.update(
                        label=label,
                        rate_hz=offered,
                        estimator=est,
                        started=ok,
                        seconds=seconds,
                        bare_ms_p50=bare_p50,
                        bare_hz=bare_hz,
                        bare_cpu_ms_p50=bare_cpu_p50,
                        throughput_ratio=res["delivered_hz"] / min(offered, bare_hz),
                        saturated_ratio=res["delivered_hz"] / bare_hz,
                        e2e_p50_over_bare=res["e2e_ms"]["p50"] / bare_p50,
                        loadavg=[round(x, 2) for x in load],
                        health=health,
                        exited={k: v for k, v in stack.alive().items() if v is not None},
                    )
                    runs.append(res)
                    print(
                        f"   {label}: e2e p50 {res['e2e_ms']['p50']:.1f} ms, dropped {res['dropped_frac']:.3f}, "
                        f"load {load[0]:.1f}",
                        file=sys.stderr,
                        flush=True,
                    )
        finally:
            stack.stop_all()
            if old is None:
                os.environ.pop("TAGVIO_ZENOH_CONNECT", None)
            else:
                os.environ["TAGVIO_ZENOH_CONNECT"] = old
    return {"runs": runs, "idle_cpu_pct": idle_cpu_pct, "hot_path": hot}


def run(quick: bool) -> dict[str, Any]:
    """The pipeline section: the 20 Hz multitag run at the top level, every run in ``runs``."""
    if quick:
        rates = [("20 Hz", 20.0, "multitag"), ("60 Hz", 60.0, "multitag")]
        out = run_pipeline(rates, seconds=6.0, warm_s=1.5, n_frames=12)
    else:
        rates = [
            ("20 Hz", 20.0, "multitag"),
            ("60 Hz", 60.0, "multitag"),
            ("max", 0.0, "multitag"),
            ("20 Hz iqr+fir", 20.0, "iqr+fir"),
        ]
        out = run_pipeline(rates, seconds=20.0, warm_s=3.0, n_frames=24)
    head = out["runs"][0]
    out.update(
        rate_hz=head["rate_hz"],
        e2e_ms={k: head["e2e_ms"][k] for k in ("p50", "p99", "max")},
        dropped_frac=head["dropped_frac"],
        throughput_ratio=head["throughput_ratio"],
        bare_ms_p50=head["bare_ms_p50"],
        loadavg=head["loadavg"],
        detector_cpu_over_bare_cpu=head["detector_cpu_over_bare_cpu"],
    )
    sat = [r for r in out["runs"] if r["label"] == "max"]
    if sat:
        out["saturated_throughput_ratio"] = sat[0]["saturated_ratio"]
    return out


def table(res: dict[str, Any]) -> list[str]:
    """Markdown table of the runs, then the goals measured against the 20 Hz run."""
    lines = [
        "| run | estimator | rate Hz | tags | e2e p50 ms | p99 | max | det age p50 | pose age p50 | dropped | "
        "delivered Hz | thr ratio | bare ms | load |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    cpu_lines = [
        "",
        "CPU ms per frame (all threads of each process, over the window) vs bare pupil-apriltags thread CPU:",
        "| run | bare | camera | detector | estimator | px4bridge | detector / bare |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["runs"]:
        lines.append(
            f"| {r['label']} | {r['estimator']} | {r['rate_hz']:g} | {r['tags_per_frame']:.1f} | "
            f"{r['e2e_ms']['p50']:.2f} | {r['e2e_ms']['p99']:.2f} | {r['e2e_ms']['max']:.2f} | "
            f"{r['detections_age_ms']['p50']:.2f} | {r['pose_age_ms']['p50']:.2f} | {r['dropped_frac']:.3f} | "
            f"{r['delivered_hz']:.1f} | {r['throughput_ratio']:.2f} | {r['bare_ms_p50']:.2f} | {r['loadavg'][0]:.1f} |"
        )
        c = r.get("cpu_ms_per_frame", {})
        cpu_lines.append(
            f"| {r['label']} | {r.get('bare_cpu_ms_p50', float('nan')):.2f} | "
            + " | ".join(
                f"{c.get(n, float('nan')):.2f}" for n in ("camera", "detector", "estimator", "px4bridge")
            )
            + f" | {r.get('detector_cpu_over_bare_cpu', float('nan')):.3f} |"
        )
    lines += cpu_lines
    hp = res.get("hot_path")
    if hp:
        lines += [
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
    if "idle_cpu_pct" in res:
        lines.append(
            "idle CPU % (no frames flowing): "
            + ", ".join(f"{k} {v:g}" for k, v in res["idle_cpu_pct"].items())
        )
    b = res["bare_ms_p50"]
    p50, p99 = res["e2e_ms"]["p50"], res["e2e_ms"]["p99"]
    lines.append(
        f"goals at {res['rate_hz']:g} Hz: e2e p50 {p50:.2f} ms vs 1.15 x bare + 2 = {1.15 * b + 2:.2f} ms; "
        f"p99 {p99:.2f} vs 2 x p50 = {2 * p50:.2f} ms; dropped {res['dropped_frac']:.3f} (goal 0)"
    )
    if "saturated_throughput_ratio" in res:
        lines.append(
            f"saturated pipeline throughput / bare detector throughput: {res['saturated_throughput_ratio']:.2f}"
        )
    return lines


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
    a = ap.parse_args()
    if a.profile:
        pdir = Path(a.profile).resolve()
        pdir.mkdir(parents=True, exist_ok=True)
        r = run_pipeline([("20 Hz", 20.0, "multitag")], a.seconds, 3.0, 24, profile_dir=pdir)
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
