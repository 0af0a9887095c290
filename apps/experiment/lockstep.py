"""Lockstep flights: every service core in one process on one simulated clock.

The same cores the live services run, wired in memory instead of Zenoh and UDP:

    Autopilot (services.sim) <-bytes-> MavlinkEndpoint <-bytes-> BridgeCore (services.px4bridge)
    Renderer (tagvio.render) -> DetectorCore -> estimator (services.estimator) -> BridgeCore
    OffboardCore (services.offboard) -> BridgeCore (setpoints, arm + offboard handshake)

One SimClock drives all of them; the loop advances it by ``step_ms`` (4 ms), steps the
autopilot by the same amount, and exchanges the MAVLink datagrams both ways every tick.
Camera frames are rendered at the scenario's rate from the truth pose at the frame's stamp
(mid-exposure, with motion blur from the truth velocities); the frame's pose reaches the
bridge after the modelled delays of ``LockstepTiming`` (camera, detector, estimator,
transport), so the EKF fuses it with a realistic, deterministic latency. Nothing reads the
wall clock except the cores' own compute-time figures (detector_ms, compute_ms), which go to
timing.json and never into metrics.json: a seed gives the same metrics.json every time.
"""

from __future__ import annotations

import heapq
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from apps.experiment.scenario import Scenario
from tagvio import keys, wire
from tagvio.clock import SimClock

log = logging.getLogger("apps.experiment")

START_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: a fixed epoch keeps runs identical
TAIL_S = 4.0  # simulated seconds after the trajectory's end (landing, disarm)


@dataclass
class FlightLog:
    """Messages of one flight per key, in arrival order: ``{key: [(arrival_ns, msg)]}``."""

    per_key: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    order: list[tuple[str, int]] = field(default_factory=list)

    def add(self, key: str, t_ns: int, msg: dict[str, Any]) -> None:
        """Keep one message."""
        lst = self.per_key.setdefault(key, [])
        self.order.append((key, len(lst)))
        lst.append((t_ns, msg))

    def in_order(self) -> list[tuple[str, dict[str, Any], int]]:
        """``(key, msg, arrival_ns)`` in arrival order (for the Rerun writer)."""
        return [(k, self.per_key[k][i][1], self.per_key[k][i][0]) for k, i in self.order]


class _Events:
    """A time-ordered queue of callbacks (stable for equal times)."""

    def __init__(self) -> None:
        self._heap: list[tuple[int, int, Callable[[], None]]] = []
        self._n = 0

    def at(self, t_ns: int, fn: Callable[[], None]) -> None:
        self._n += 1
        heapq.heappush(self._heap, (t_ns, self._n, fn))

    def run_due(self, now_ns: int) -> None:
        while self._heap and self._heap[0][0] <= now_ns:
            _, _, fn = heapq.heappop(self._heap)
            fn()


def _truth_msg(tr: dict[str, Any], seq: int) -> dict[str, Any]:
    return {
        **wire.header("tagvio.Truth/1", stamp_ns=int(tr["stamp_ns"]), seq=seq, source="sim"),
        "p": [float(x) for x in tr["p"]],
        "q": [float(x) for x in tr["q"]],
        "v": [float(x) for x in tr["v"]],
        "w": [float(x) for x in tr["w"]],
        "armed": bool(tr["armed"]),
        "t_sim_ns": int(tr["t_sim_ns"]),
    }


@dataclass
class LockstepResult:
    """What a lockstep run produced."""

    log: FlightLog
    metrics: dict[str, Any]
    wall_s: float
    sim_s: float
    timing: dict[str, Any]
    events: list[str]


def run_lockstep(
    scn: Scenario,
    out_dir: str | Path,
    *,
    rrd: bool = False,
    record_images: bool = False,
    progress: bool = False,
) -> LockstepResult:
    """Fly the scenario in lockstep; write metrics.json, report.md, plots/, recording.mcap (+ viz.rrd)."""
    from apps import analysis
    from services.detector.config import Config as DetectorConfig
    from services.detector.core import DetectorCore
    from services.estimator.factory import make_estimator
    from services.offboard.core import OffboardCore
    from services.px4bridge.config import Config as BridgeConfig
    from services.px4bridge.core import BridgeCore
    from services.recorder.mcapio import McapRecorder
    from services.sim.autopilot import Autopilot
    from services.sim.config import Config as SimConfig
    from services.sim.mavlink_endpoint import MavlinkEndpoint
    from tagvio.config import load_config
    from tagvio.geometry import quat_to_rot, transform_from_pq
    from tagvio.render import Renderer
    from tagvio.tagmap import load_map
    from tagvio.trajectory import Trajectory
    from tagvio.vehicle import load_vehicle

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    timing_cfg = scn.lockstep
    tag_map = load_map(scn.map_path)
    vehicle_file = scn.vehicle_file(out)
    vehicle = load_vehicle(vehicle_file)
    T_BC = np.asarray(vehicle.T_BC, dtype=np.float64)
    R_BC = T_BC[:3, :3]
    camera = scn.camera_model()
    cam_name = camera.name
    traj = Trajectory(scn.trajectory_params())
    start = scn.launch or (float(traj.waypoints[0][0]), float(traj.waypoints[0][1]))

    clock = SimClock(START_NS)
    sim_over = {
        "vehicle": vehicle_file,
        "seed": scn.seed,
        "start_position": (float(start[0]), float(start[1]), 0.0),
        "start_yaw_deg": float(np.degrees(traj.params.yaw)),
        **scn.sim,
    }
    ap = Autopilot(load_config(SimConfig, None, overrides=sim_over), clock=clock)
    ep = MavlinkEndpoint(ap)
    bridge = BridgeCore(
        load_config(BridgeConfig, None, overrides={"offboard": True, **scn.px4bridge}),
        clock,
        source="px4bridge",
    )
    renderer = Renderer(tag_map, camera, scn.effects(), seed=scn.seed)
    detector = DetectorCore(
        load_config(DetectorConfig, None, overrides={"quad_decimate": 2.0, **scn.detector}),
        tag_map,
        camera,
        source="detector",
    )
    estimator = make_estimator(scn.estimator, tag_map, T_BC, camera)
    offboard = OffboardCore(traj, clock, source="offboard", arm=True)

    flog = FlightLog()
    rec = McapRecorder(
        out / "recording.mcap", clock=clock, flush_s=5.0, metadata={"mode": "lockstep", **scn.info()}
    )
    vo_key = keys.vo(name="main")

    def publish(key: str, msg: dict[str, Any], t_ns: int | None = None) -> None:
        t = clock.now_ns() if t_ns is None else t_ns
        flog.add(key, t, msg)
        rec.write(
            key, wire.encode(msg, check=False), log_time_ns=t, schema=msg["schema"], stamp_ns=msg["stamp_ns"]
        )

    info_msg = {
        **wire.header("tagvio.CameraInfo/1", stamp_ns=clock.now_ns(), seq=1, source="camera"),
        **camera.to_message_fields(),
        "T_BC": [float(x) for x in T_BC.reshape(-1)],
    }
    publish(keys.camera_info(c=cam_name), wire.validate(info_msg))

    events = _Events()
    latest_ekf: dict[str, Any] | None = None
    to_ap: list[bytes] = []
    det_wall: list[float] = []
    est_wall: list[float] = []
    render_wall: list[float] = []
    seqs = {"frame": 0, "det": 0, "truth": 0}

    def bridge_in(datagrams: list[bytes]) -> None:
        nonlocal latest_ekf
        for d in datagrams:
            for m in bridge.receive(d):
                if m.get("schema") == "tagvio.Odometry/1":
                    latest_ekf = m
                    publish(keys.ekf_odometry(), m)
        to_ap.extend(bridge.take_outgoing())

    def deliver_pose(vp: dict[str, Any]) -> None:
        publish(vo_key, vp)
        to_ap.extend(bridge.on_vision_pose(vp))

    def camera_frame() -> None:
        tr = ap.truth()
        stamp = int(tr["stamp_ns"])
        T_WB = transform_from_pq(tr["p"], tr["q"])
        T_WC = T_WB @ T_BC
        R_WB = quat_to_rot(tr["q"])
        w_B = np.asarray(tr["w"], dtype=np.float64)
        v_W = np.asarray(tr["v"], dtype=np.float64) + R_WB @ np.cross(w_B, T_BC[:3, 3])
        w_C = R_BC.T @ w_B
        t0 = time.perf_counter()
        img = renderer.render(T_WC, v_W=v_W, w_C=w_C, index=seqs["frame"])
        render_wall.append(time.perf_counter() - t0)
        seqs["frame"] += 1
        if record_images:
            frame = {
                **wire.header("tagvio.Frame/1", stamp_ns=stamp, seq=seqs["frame"], source="camera"),
                "camera": cam_name,
                "width": camera.width,
                "height": camera.height,
                "encoding": "mono8",
                "data": img.tobytes(),
                "exposure_s": float(scn.camera.get("exposure_s", 0.0)),
            }
            publish(keys.image(c=cam_name), frame)
        ready = stamp + round(timing_cfg.camera_ms * 1e6)
        frame_seq = seqs["frame"]

        def detect() -> None:
            seqs["det"] += 1
            det = detector.detect(
                img, stamp_ns=stamp, seq=seqs["det"], frame_seq=frame_seq, camera_name=cam_name
            )
            det_wall.append(float(det["detector_ms"]))
            t_det = ready + round(timing_cfg.detector_ms * 1e6)
            publish(keys.detections(), det, t_det)
            ekf_now = latest_ekf

            def estimate() -> None:
                vp = estimator.update(det, ekf_now)
                est_wall.append(float(vp.get("compute_ms", 0.0)))
                t_vp = t_det + round(timing_cfg.estimator_ms * 1e6)
                flog_t = t_vp + round(timing_cfg.transport_ms * 1e6)
                events.at(flog_t, lambda: deliver_pose(vp))

            events.at(t_det, estimate)

        events.at(ready, detect)

    step_ns = round(timing_cfg.step_ms * 1e6)
    cam_period = round(1e9 / scn.rate_hz)
    sp_period = round(1e9 / 20.0)
    truth_period = round(1e9 / 50.0)
    t_end_ns = clock.now_ns() + round((traj.duration + TAIL_S) * 1e9)
    next_cam = clock.now_ns() + cam_period
    next_sp = clock.now_ns()
    next_truth = clock.now_ns()
    sim_t0 = clock.now_ns()
    next_report = 10.0
    offboard.start()
    traj_end_ns = clock.now_ns() + round(traj.duration * 1e9)
    while clock.now_ns() < t_end_ns:
        now = clock.now_ns()
        if now >= traj_end_ns and not ap.armed:
            break  # landed and disarmed: the flight is over
        if now >= next_sp:
            next_sp += sp_period
            sp = offboard.tick()
            publish(keys.setpoint(), sp)
            to_ap.extend(bridge.on_setpoint(sp))
        if now >= next_truth:
            next_truth += truth_period
            seqs["truth"] += 1
            publish(keys.truth(), _truth_msg(ap.truth(), seqs["truth"]))
        if now >= next_cam:
            next_cam += cam_period
            camera_frame()
        events.run_due(now)
        to_ap.extend(bridge.tick())
        for d in to_ap:
            ep.receive(d)
        to_ap.clear()
        clock.advance(step_ns / 1e9)
        ap.step(step_ns / 1e9)
        bridge_in(ep.poll_outgoing())
        if progress and (clock.now_ns() - sim_t0) / 1e9 >= next_report:
            log.info(
                "t = %.0f s sim, %.1f s wall, %s",
                next_report,
                time.perf_counter() - wall0,
                ap.status().get("mode"),
            )
            next_report += 10.0
    rec.close()
    sim_s = (clock.now_ns() - sim_t0) / 1e9
    wall_s = time.perf_counter() - wall0

    modelled = {
        "latency_ms": {"p50": timing_cfg.latency_ms, "p99": timing_cfg.latency_ms},
        "detector_ms": {"p50": timing_cfg.detector_ms},
        "estimator_ms": {"p50": timing_cfg.estimator_ms},
    }
    data = analysis.FlightData.from_messages(flog.per_key, vo_name="main")
    metrics = analysis.analyse(data, info=scn.info(), timing=modelled)

    def p50(x: list[float], scale: float = 1.0) -> float | None:
        return round(float(np.median(x)) * scale, 3) if x else None

    timing = {
        "mode": "lockstep",
        "wall_s": round(wall_s, 2),
        "sim_s": round(sim_s, 2),
        "realtime_factor": round(sim_s / wall_s, 2) if wall_s else None,
        "measured_ms": {
            "render_p50": p50(render_wall, 1e3),
            "detector_p50": p50(det_wall),
            "estimator_p50": p50(est_wall),
        },
        "modelled_ms": modelled,
    }
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    ev = [f"{e}" for e in getattr(ap.events, "items", [])] if hasattr(ap, "events") else []
    notes = [
        "Lockstep run: latency_ms, detector_ms and estimator_ms in metrics.json are the modelled "
        f"(deterministic) delays {modelled}; the measured compute times are in timing.json: "
        f"{timing['measured_ms']}.",
        f"Simulated {sim_s:.1f} s in {wall_s:.1f} s of wall time.",
    ]
    analysis.write_outputs(data, metrics, out, notes=notes)
    if rrd:
        from services.viz.core import write_rrd

        write_rrd(str(out / "viz.rrd"), tag_map, camera, T_BC, flog.in_order())
    return LockstepResult(flog, metrics, wall_s, sim_s, timing, ev)
