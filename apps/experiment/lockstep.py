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
from typing import Any, ClassVar

import numpy as np

from apps.experiment.scenario import Scenario
from services.camera.core import FrameEncoder, camera_info_message
from services.sim.autopilot import truth_message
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


@dataclass
class LockstepResult:
    """What a lockstep run produced."""

    log: FlightLog
    metrics: dict[str, Any]
    wall_s: float
    sim_s: float
    timing: dict[str, Any]
    events: list[str]


class _Flight:
    """One lockstep flight: the cores, the simulated clock, the event queue and what they publish."""

    def __init__(self, scn: Scenario, out: Path, *, record_images: bool) -> None:
        from services.detector.config import Config as DetectorConfig
        from services.detector.core import DetectorCore
        from services.estimator.factory import make_estimator
        from services.offboard.core import OffboardCore
        from services.px4bridge.config import Config as BridgeConfig
        from services.px4bridge.core import BridgeCore
        from services.recorder.mcapio import McapRecorder
        from services.sim.config import Config as SimConfig
        from tagvio.config import load_config
        from tagvio.render import Renderer
        from tagvio.tagmap import load_map
        from tagvio.trajectory import Trajectory
        from tagvio.vehicle import load_vehicle

        self.scn = scn
        self.out = out
        self.timing = scn.lockstep
        self.record_images = record_images
        self.tag_map = load_map(scn.map_path)
        vehicle_file = scn.vehicle_file(out)
        self.T_BC = np.asarray(load_vehicle(vehicle_file).T_BC, dtype=np.float64)
        self.camera = scn.camera_model()
        self.traj = Trajectory(scn.trajectory_params())
        start = scn.launch or (float(self.traj.waypoints[0][0]), float(self.traj.waypoints[0][1]))
        self.clock = SimClock(START_NS)
        sim_over = {
            "vehicle": vehicle_file,
            "seed": scn.seed,
            "start_position": (float(start[0]), float(start[1]), 0.0),
            "start_yaw_deg": float(np.degrees(self.traj.params.yaw)),
            **scn.sim,
        }
        self.sim_cfg = load_config(SimConfig, None, overrides=sim_over)
        self.ap, self.ep = self.make_autopilot()
        bridge_over = {"offboard": True, **self.bridge_extra, **scn.px4bridge}
        bridge_cfg = load_config(BridgeConfig, None, overrides=bridge_over)
        self.bridge = BridgeCore(bridge_cfg, self.clock, source="px4bridge")
        world = scn.world_tags(self.tag_map)  # drawn, but in no map the pipeline gets
        self.renderer = Renderer(self.tag_map, self.camera, scn.effects(), seed=scn.seed, extra=world)
        det_cfg = load_config(DetectorConfig, None, overrides={"quad_decimate": 2.0, **scn.detector})
        believed = load_map(scn.estimator_map) if scn.estimator_map else self.tag_map  # a map may be wrong
        self.detector = DetectorCore(det_cfg, believed, self.camera, source="detector")
        self.estimator = make_estimator(scn.estimator, believed, self.T_BC, self.camera)
        self.offboard = OffboardCore(self.traj, self.clock, source="offboard", arm=True)
        self.flog = FlightLog()
        self.rec = McapRecorder(
            out / "recording.mcap", clock=self.clock, flush_s=5.0, metadata={"mode": "lockstep", **scn.info()}
        )
        self.events = _Events()
        self.latest_ekf: dict[str, Any] | None = None
        self.to_ap: list[bytes] = []
        self.wall: dict[str, list[float]] = {"render": [], "detector": [], "estimator": []}
        self.seqs = {"frame": 0, "det": 0, "truth": 0}
        self.frames = FrameEncoder(self.camera.name)

    bridge_extra: ClassVar[dict[str, Any]] = {}
    """px4bridge settings of this kind of flight (the scenario's px4bridge section overrides them)."""

    def make_autopilot(self) -> tuple[Any, Any]:
        """(autopilot, its MAVLink endpoint): our simulated vehicle and autopilot (px4hil.py: PX4)."""
        from services.sim.autopilot import Autopilot
        from services.sim.mavlink_endpoint import MavlinkEndpoint

        ap = Autopilot(self.sim_cfg, clock=self.clock)
        return ap, MavlinkEndpoint(ap)

    def before_fly(self) -> None:
        """Work before the trajectory starts (nothing here; PX4 boots and converges in px4hil.py)."""

    def close(self) -> None:
        """Release what the flight holds (nothing here; PX4 in px4hil.py); called even on errors."""

    def add_metrics(self, data: Any, metrics: dict[str, Any], notes: list[str]) -> None:
        """Extra metrics and report notes of this kind of flight (none here)."""

    def hand_over(self, msg: dict[str, Any]) -> dict[str, Any]:
        """What one core hands the next: the message itself, as a composed group does.

        Delivery ``direct``; tests/experiment/test_experiment.py flies with the wire's
        decoded copy instead (separate processes) and gets the same metrics.json.
        """
        return msg

    def publish(self, key: str, msg: dict[str, Any], t_ns: int | None = None) -> None:
        """Keep a message (flight log and MCAP) as arriving at ``t_ns`` (default now)."""
        t = self.clock.now_ns() if t_ns is None else t_ns
        self.flog.add(key, t, msg)
        self.rec.write(
            key, wire.encode(msg, check=False), log_time_ns=t, schema=msg["schema"], stamp_ns=msg["stamp_ns"]
        )

    def publish_camera_info(self) -> None:
        """The camera's CameraInfo (with T_BC), once at the start."""
        cam = self.camera
        msg = camera_info_message(
            cam, name=cam.name, stamp_ns=self.clock.now_ns(), seq=1, source="camera", T_BC=self.T_BC
        )
        self.publish(keys.camera_info(c=cam.name), wire.validate(msg))

    def bridge_in(self, datagrams: list[bytes]) -> None:
        """The autopilot's datagrams into the bridge; its EKF odometry published."""
        for d in datagrams:
            for m in self.bridge.receive(d):
                if m.get("schema") == "tagvio.Odometry/1":
                    self.latest_ekf = self.hand_over(m)
                    self.publish(keys.ekf_odometry(), m)
        self.to_ap.extend(self.bridge.take_outgoing())

    def _render(self) -> tuple[int, Any]:
        """(capture stamp, image) of the camera at the truth pose, blurred by the truth velocities."""
        from tagvio.geometry import quat_to_rot, transform_from_pq

        tr = self.ap.truth()
        T_BC = self.T_BC
        T_WB = transform_from_pq(tr["p"], tr["q"])
        R_WB = quat_to_rot(tr["q"])
        w_B = np.asarray(tr["w"], dtype=np.float64)
        v_W = np.asarray(tr["v"], dtype=np.float64) + R_WB @ np.cross(w_B, T_BC[:3, 3])
        t0 = time.perf_counter()
        img = self.renderer.render(T_WB @ T_BC, v_W=v_W, w_C=T_BC[:3, :3].T @ w_B, index=self.seqs["frame"])
        self.wall["render"].append(time.perf_counter() - t0)
        self.seqs["frame"] += 1
        return int(tr["stamp_ns"]), img

    def _publish_frame(self, stamp: int, img: Any) -> None:
        frame = self.frames.encode(
            img,
            stamp_ns=stamp,
            seq=self.seqs["frame"],
            source="camera",
            exposure_s=float(self.scn.camera.get("exposure_s", 0.0)),
        )
        self.publish(keys.image(c=self.camera.name), frame)

    def camera_frame(self) -> None:
        """Render a frame now; detection, estimation and delivery follow after the modelled delays."""
        stamp, img = self._render()
        if self.record_images:
            self._publish_frame(stamp, img)
        ready = stamp + round(self.timing.camera_ms * 1e6)
        frame_seq = self.seqs["frame"]
        self.events.at(ready, lambda: self._detect(img, stamp, frame_seq, ready))

    def _detect(self, img: Any, stamp: int, frame_seq: int, ready: int) -> None:
        self.seqs["det"] += 1
        det = self.detector.detect(
            img, stamp_ns=stamp, seq=self.seqs["det"], frame_seq=frame_seq, camera_name=self.camera.name
        )
        self.wall["detector"].append(float(det["detector_ms"]))
        t_det = ready + round(self.timing.detector_ms * 1e6)
        self.publish(keys.detections(), det, t_det)
        ekf_now = self.latest_ekf
        handed = self.hand_over(det)
        self.events.at(t_det, lambda: self._estimate(handed, ekf_now, t_det))

    def _estimate(self, det: dict[str, Any], ekf_now: dict[str, Any] | None, t_det: int) -> None:
        vp = self.estimator.update(det, ekf_now)
        self.wall["estimator"].append(float(vp.get("compute_ms", 0.0)))
        t_vp = t_det + round(self.timing.estimator_ms * 1e6)
        self.events.at(t_vp + round(self.timing.transport_ms * 1e6), lambda: self._deliver(vp))

    def _deliver(self, vp: dict[str, Any]) -> None:
        self.publish(keys.vo(name="main"), vp)
        self.to_ap.extend(self.bridge.on_vision_pose(self.hand_over(vp)))

    def fly(self, progress: bool, wall0: float) -> float:
        """Run the loop to the landing (or the trajectory's end + TAIL_S); simulated seconds flown."""
        clock, ap = self.clock, self.ap
        step_ns = round(self.timing.step_ms * 1e6)
        periods = {"cam": round(1e9 / self.scn.rate_hz), "sp": round(1e9 / 20.0), "truth": round(1e9 / 50.0)}
        t_end_ns = clock.now_ns() + round((self.traj.duration + TAIL_S) * 1e9)
        due = {"cam": clock.now_ns() + periods["cam"], "sp": clock.now_ns(), "truth": clock.now_ns()}
        sim_t0 = clock.now_ns()
        next_report = 10.0
        self.offboard.start()
        traj_end_ns = clock.now_ns() + round(self.traj.duration * 1e9)
        while clock.now_ns() < t_end_ns:
            now = clock.now_ns()
            if now >= traj_end_ns and not ap.armed:
                break  # landed and disarmed: the flight is over
            self._tick(now, due, periods)
            clock.advance(step_ns / 1e9)
            ap.step(step_ns / 1e9)
            self.bridge_in(self.ep.poll_outgoing())
            if progress and (clock.now_ns() - sim_t0) / 1e9 >= next_report:
                log.info(
                    "t = %.0f s sim, %.1f s wall, %s",
                    next_report,
                    time.perf_counter() - wall0,
                    ap.status().get("mode"),
                )
                next_report += 10.0
        self.rec.close()
        return (clock.now_ns() - sim_t0) / 1e9

    def _tick(self, now: int, due: dict[str, int], periods: dict[str, int], setpoints: bool = True) -> None:
        """One step's work before the clock advances: setpoint, truth, frame, due events, MAVLink out."""
        if setpoints and now >= due["sp"]:
            due["sp"] += periods["sp"]
            sp = self.offboard.tick()
            self.publish(keys.setpoint(), sp)
            self.to_ap.extend(self.bridge.on_setpoint(self.hand_over(sp)))
        if now >= due["truth"]:
            due["truth"] += periods["truth"]
            self.seqs["truth"] += 1
            self.publish(keys.truth(), truth_message(self.ap, self.seqs["truth"]))
        if now >= due["cam"]:
            due["cam"] += periods["cam"]
            self.camera_frame()
        self.events.run_due(now)
        self.to_ap.extend(self.bridge.tick())
        for d in self.to_ap:
            self.ep.receive(d)
        self.to_ap.clear()

    def timing_report(self, wall_s: float, sim_s: float) -> dict[str, Any]:
        """timing.json: wall and simulated time, measured compute times, the modelled delays."""

        def p50(x: list[float], scale: float = 1.0) -> float | None:
            return round(float(np.median(x)) * scale, 3) if x else None

        t = self.timing
        return {
            "mode": "lockstep",
            "wall_s": round(wall_s, 2),
            "sim_s": round(sim_s, 2),
            "realtime_factor": round(sim_s / wall_s, 2) if wall_s else None,
            "measured_ms": {
                "render_p50": p50(self.wall["render"], 1e3),
                "detector_p50": p50(self.wall["detector"]),
                "estimator_p50": p50(self.wall["estimator"]),
            },
            "modelled_ms": {
                "latency_ms": {"p50": t.latency_ms, "p99": t.latency_ms},
                "detector_ms": {"p50": t.detector_ms},
                "estimator_ms": {"p50": t.estimator_ms},
            },
        }


def run_lockstep(
    scn: Scenario,
    out_dir: str | Path,
    *,
    rrd: bool = False,
    record_images: bool = False,
    progress: bool = False,
    flight_cls: Callable[..., _Flight] | None = None,
) -> LockstepResult:
    """Fly the scenario in lockstep; write metrics.json, report.md, plots/, recording.mcap (+ viz.rrd).

    ``flight_cls``: another kind of flight (apps/experiment/px4hil.py: PX4 SITL instead of our
    autopilot); default our simulator.
    """
    from apps import analysis

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    flight = (flight_cls or _Flight)(scn, out, record_images=record_images)
    try:
        flight.publish_camera_info()
        flight.before_fly()
        sim_s = flight.fly(progress, wall0)
    finally:
        flight.close()
    wall_s = time.perf_counter() - wall0
    timing = flight.timing_report(wall_s, sim_s)
    modelled = timing["modelled_ms"]
    data = analysis.FlightData.from_messages(flight.flog.per_key, vo_name="main")
    metrics = analysis.analyse(data, info=scn.info(), timing=modelled)
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    ap = flight.ap
    ev = [f"{e}" for e in getattr(ap.events, "items", [])] if hasattr(ap, "events") else []
    notes = [
        "Lockstep run: latency_ms, detector_ms and estimator_ms in metrics.json are the modelled "
        f"(deterministic) delays {modelled}; the measured compute times are in timing.json: "
        f"{timing['measured_ms']}.",
        f"Simulated {sim_s:.1f} s in {wall_s:.1f} s of wall time.",
    ]
    flight.add_metrics(data, metrics, notes)
    analysis.write_outputs(data, metrics, out, notes=notes)
    if rrd:
        from services.viz.core import write_rrd

        write_rrd(str(out / "viz.rrd"), flight.tag_map, flight.camera, flight.T_BC, flight.flog.in_order())
    return LockstepResult(flight.flog, metrics, wall_s, sim_s, timing, ev)
