"""Live flights: the real services as processes over Zenoh and MAVLink, in real time.

``run_live`` starts, in this order, each as ``python -m apps.cli run SERVICE ...`` with its
output in ``DIR/logs/<service>.log``:

1. a private Zenoh router on a free loopback port (``TAGVIO_ZENOH_CONNECT`` points every
   other process at it, so nothing else on the machine sees the flight);
2. recorder (every key but the frames, into ``DIR/recording.mcap``);
3. sim (the autopilot on a free UDP port pair), camera (source ``sim``), detector,
   estimator (``vo/main``), px4bridge (offboard enabled);
4. once each of them reports Health, offboard (the trajectory, ``arm`` true, exits when done),
   and the scenario's ``faults`` (faults.py: kill -9 a service mid-flight, restart it) from then on.

After the offboard service exits (and a few seconds for the landing and disarm) every
process gets SIGTERM (the recorder last, so the file is complete) and the recording is
analysed with ``apps.analysis.report_from_recording`` into the same files a lockstep run
writes. Real time here means the flight takes the trajectory's duration plus ~15 s.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import yaml

from apps.experiment.faults import Injector, describe, outcomes
from apps.experiment.px4sitl import Px4Backend
from apps.experiment.scenario import REPO, Scenario
from tagvio.ports import free_tcp_port, free_udp_port, wait_tcp_port

log = logging.getLogger("apps.experiment.live")

TAIL_S = 6.0
SERVICES_BEFORE_OFFBOARD = ("sim", "camera", "detector", "estimator-main", "px4bridge", "recorder")


def _flow(v: Any) -> str:
    """A value as one line of YAML (for --set key=value)."""
    text: str = yaml.safe_dump(v, default_flow_style=True, width=10_000).strip()
    return text.removesuffix("...").strip()


def _sets(values: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for k, v in values.items():
        out += ["--set", f"{k}={_flow(v)}"]
    return out


class _Procs:
    """Child processes with log files; stopped in reverse start order; killable and restartable."""

    def __init__(self, env: dict[str, str], log_dir: Path) -> None:
        self.env = env
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen[bytes], IO[bytes]]] = []
        self.args: dict[str, tuple[str, ...]] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        return self.start_module(name, "apps.cli", *args)

    def start_module(self, name: str, module: str, *args: str) -> subprocess.Popen[bytes]:
        """Start ``python -m module args...`` as ``name`` (restartable like start)."""
        f = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop_all
        p = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            env=self.env,
            cwd=REPO,
            stdout=f,
            stderr=subprocess.STDOUT,
        )
        self.procs.append((name, p, f))
        self.args[name] = (module, *args)
        return p

    def kill9(self, name: str) -> None:
        """SIGKILL the running process ``name`` (a fault)."""
        for n, p, _ in self.procs:
            if n == name and p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait()

    def restart(self, name: str) -> None:
        """Start ``name`` again with its arguments (its log continues)."""
        self.start_module(name, *self.args[name])

    def dead(self) -> list[str]:
        return [n for n, p, _ in self.procs if p.poll() is not None]

    def stop(self, name: str, timeout: float = 5.0) -> None:
        for n, p, _ in self.procs:
            if n == name and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    def stop_all(self) -> dict[str, int | None]:
        for n, _, _ in reversed(self.procs):
            self.stop(n)
        codes = {n: p.returncode for n, p, _ in self.procs}  # a restarted service: its last process
        for _, _, f in self.procs:
            f.close()
        return codes


def _camera_info_file(scn: Scenario, out: Path) -> Path:
    cam = scn.camera_model()
    K = [float(x) for x in cam.K.reshape(-1)]
    D = [float(x) for x in cam.D.reshape(-1)]
    doc = {
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_name": cam.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": K},
        "distortion_model": cam.model,
        "distortion_coefficients": {"rows": 1, "cols": len(D), "data": D},
    }
    p = out / "camera_info.yaml"
    p.write_text(f"# camera of scenario {scn.name}\n" + yaml.safe_dump(doc, sort_keys=False))
    return p


def _trajectory_file(scn: Scenario, out: Path) -> Path:
    from apps.experiment.scenario import resolve_path

    if isinstance(scn.trajectory, str):
        return resolve_path(scn.trajectory, scn.path).resolve()
    p = out / "trajectory.yaml"
    p.write_text(yaml.safe_dump({"offboard_control": {"ros__parameters": scn.trajectory}}, sort_keys=False))
    return p


def run_live(
    scn: Scenario,
    out_dir: str | Path,
    *,
    rrd: bool = False,
    record_images: bool = False,
    autopilot: str = "sim",
    px4_params: Path | None = None,
    px4_set: Sequence[str] = (),
) -> dict[str, Any]:
    """Fly the scenario with the real processes; analyse the recording; return the metrics.

    ``autopilot``: ``sim`` (our simulator) or ``px4-sitl`` (PX4 SITL from PX4_SITL_DIR with
    ``px4_params`` and ``px4_set`` NAME=VALUE overrides; see px4sitl.py).
    """
    from apps.analysis import load_recording, report_from_recording
    from tagvio import keys
    from tagvio.bus import Bus, BusProfile

    out = Path(out_dir).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    traj = scn.trajectory_params()
    from tagvio.trajectory import Trajectory

    duration = Trajectory(traj).duration
    vehicle_file = scn.vehicle_file(out)
    start = scn.launch or (float(traj.StartingPoint[0]), float(traj.StartingPoint[1]))
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    udp_sim, udp_bridge = free_udp_port(), free_udp_port()
    env = {**os.environ, "TAGVIO_ZENOH_CONNECT": endpoint, "PYTHONUNBUFFERED": "1"}
    procs = _Procs(env, out / "logs")
    backend = Px4Backend(scn, out, px4_params, list(px4_set)) if autopilot == "px4-sitl" else None
    c = scn.camera
    effects: dict[str, Any] = {
        k: c[k]
        for k in ("exposure_s", "noise_sigma", "shot_noise", "vignetting", "gain_jitter", "rolling_shutter_s")
        if k in c
    }
    wall0 = time.monotonic()
    codes: dict[str, int | None] = {}
    stop_faults = threading.Event()
    injector = Injector(scn.faults, procs.kill9, procs.restart, stop_faults)
    try:
        procs.start("router", "run", "router", "--listen", endpoint)
        wait_tcp_port(port, 20.0)
        health_seen: dict[str, str] = {}
        lock = threading.Lock()
        with Bus("experiment", profile=BusProfile.from_env(env)) as bus:
            bridge_counters: dict[str, int] = {}

            def on_health(msg: dict[str, Any], key: str) -> None:
                with lock:
                    name = key.rsplit("/", 1)[-1]
                    health_seen[name] = msg["state"]
                    if name == "px4bridge":
                        bridge_counters.update(msg["counters"])

            bus.subscribe(keys.health("uav0", "*"), on_health, expect="tagvio.Health/1")
            exclude = [] if record_images else ["--exclude", "**/image"]
            procs.start("recorder", "run", "recorder", "--out", str(out / "recording.mcap"), *exclude)
            sim_set: dict[str, Any] = {
                "seed": scn.seed,
                "start_position": [start[0], start[1], 0.0],
                "start_yaw_deg": math.degrees(traj.yaw),
                "mavlink_bind": f"127.0.0.1:{udp_sim}",
                "mavlink_remote": f"127.0.0.1:{udp_bridge}",
                **scn.sim,
            }
            if backend is None:
                procs.start("sim", "run", "sim", "--airframe", vehicle_file, *_sets(sim_set))
                connection = f"udpin:127.0.0.1:{udp_bridge}"
            else:
                connection = backend.start(procs, vehicle_file, start, float(traj.yaw))
            cam_set: dict[str, Any] = {
                "source": "sim",
                "camera": str(c.get("name", "down")),
                "camera_info": str(_camera_info_file(scn, out)),
                "vehicle": vehicle_file,
                "map": str(scn.map_path.resolve()),
                "rate_hz": scn.rate_hz,
                "seed": scn.seed,
                **effects,
            }
            if backend is None or not backend.perfect:
                procs.start("camera", "run", "camera", *_sets(cam_set))
                det_set: dict[str, Any] = {"quad_decimate": 2.0, **scn.detector}
                map_file = str(scn.map_path.resolve())
                procs.start("detector", "run", "detector", "--map", map_file, *_sets(det_set))
                est_set: dict[str, Any] = {
                    "estimator": scn.estimator,
                    "name": "main",
                    "vehicle_model": vehicle_file,
                }
                procs.start("estimator", "run", "estimator", "--map", map_file, *_sets(est_set))
            br_set: dict[str, Any] = {"offboard": True, **scn.px4bridge}
            procs.start(
                "px4bridge",
                "run",
                "px4bridge",
                "--connection",
                connection,
                *_sets(br_set),
            )
            needed = _needed_before_offboard(backend)
            deadline = time.monotonic() + 90.0
            while time.monotonic() < deadline:
                with lock:
                    ready = all(s in health_seen for s in needed)
                if ready:
                    break
                dead = procs.dead()
                if dead:
                    raise RuntimeError(f"live run: {dead} exited before the flight; see {out / 'logs'}")
                time.sleep(0.2)
            else:
                with lock:
                    missing = [s for s in needed if s not in health_seen]
                raise RuntimeError(f"live run: no Health from {missing} after 90 s; see {out / 'logs'}")
            if backend is not None:
                backend.wait_px4_timesync(lambda: bridge_counters.get("timesync_answered", 0))
            log.info(
                "all services up after %.1f s; flying %s (%.0f s)",
                time.monotonic() - wall0,
                traj.name,
                duration,
            )
            off = procs.start(
                "offboard",
                "run",
                "offboard",
                "--trajectory",
                str(_trajectory_file(scn, out)),
                *_sets({"arm": True, "exit_when_done": True, "done_hold_s": 1.0}),
            )
            injector.start()
            off.wait(timeout=duration + 120.0)
            time.sleep(TAIL_S)
    finally:
        stop_faults.set()
        codes = procs.stop_all()
        if backend is not None:
            backend.stop()
    wall = time.monotonic() - wall0
    notes = [
        f"Live run: real processes over Zenoh ({endpoint}) and MAVLink (UDP {udp_sim}/{udp_bridge}); "
        f"{wall:.0f} s of wall time; exit codes {codes}. Latencies are measured (arrival at the "
        "recorder minus the capture stamp).",
    ]
    fault_results = outcomes(load_recording(out / "recording.mcap"), injector.events) if scn.faults else []
    notes += [describe(r) for r in fault_results]
    if backend is not None:
        notes.append(f"Autopilot: PX4 SITL ({backend.sitl_dir()}), parameters in px4.params, ULog px4.ulg.")
        metrics = backend.report({**scn.info(), "name": scn.name}, notes)
    else:
        metrics = report_from_recording(
            out / "recording.mcap", out, {**scn.info(), "name": scn.name}, notes=notes
        )
    if fault_results:
        (out / "faults.json").write_text(json.dumps(fault_results, indent=2) + "\n")
        metrics["faults"] = fault_results
    (out / "timing.json").write_text(
        json.dumps({"mode": "live", "wall_s": round(wall, 1), "exit_codes": codes}, indent=2)
    )
    if rrd:
        _rrd_from_recording(scn, out, vehicle_file)
    return metrics


def _needed_before_offboard(backend: Px4Backend | None) -> tuple[str, ...]:
    """The services whose Health must be seen before offboard starts."""
    if backend is None:
        return SERVICES_BEFORE_OFFBOARD
    if backend.perfect:
        return ("px4truth", "px4bridge", "recorder")
    return ("px4truth", *(s for s in SERVICES_BEFORE_OFFBOARD if s != "sim"))


def _rrd_from_recording(scn: Scenario, out: Path, vehicle_file: str) -> None:
    from apps.analysis import load_recording
    from services.viz.core import write_rrd
    from tagvio.tagmap import load_map
    from tagvio.vehicle import load_vehicle

    per_key = load_recording(out / "recording.mcap")
    msgs = sorted(((t, k, m) for k, lst in per_key.items() for t, m in lst), key=lambda x: x[0])
    write_rrd(
        str(out / "viz.rrd"),
        load_map(scn.map_path),
        scn.camera_model(),
        load_vehicle(vehicle_file).T_BC,
        [(k, m, t) for t, k, m in msgs],
    )


def run_replay(
    scn: Scenario, recording: str | Path, out_dir: str | Path, *, rate: float = 1.0
) -> dict[str, Any]:
    """Re-estimate a recorded flight: replay it without its ``vo/**`` into a fresh estimator.

    Processes: a private router, the recorder (``DIR/recording.mcap``), an estimator
    (``scn.estimator``, ``vo/main``), then ``tagvio replay RECORDING --exclude
    'tagvio/*/vo/**' --exclude 'tagvio/*/health/**' --rate R``. The new recording holds the
    original detections, truth, setpoints and EKF, plus the new poses: its VO metrics are
    the second estimator's on identical detections (the EKF and thesis metrics are those of
    the original flight, whose EKF fused the first estimator's poses).
    """
    from apps.analysis import report_from_recording
    from tagvio import keys
    from tagvio.bus import Bus, BusProfile

    out = Path(out_dir).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    vehicle_file = scn.vehicle_file(out)
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "TAGVIO_ZENOH_CONNECT": endpoint, "PYTHONUNBUFFERED": "1"}
    procs = _Procs(env, out / "logs")
    wall0 = time.monotonic()
    try:
        procs.start("router", "run", "router", "--listen", endpoint)
        wait_tcp_port(port, 20.0)
        seen: set[str] = set()
        with Bus("experiment", profile=BusProfile.from_env(env)) as bus:
            bus.subscribe(
                keys.health("uav0", "*"),
                lambda m, k: seen.add(k.rsplit("/", 1)[-1]),
                expect="tagvio.Health/1",
            )
            procs.start("recorder", "run", "recorder", "--out", str(out / "recording.mcap"))
            est_set: dict[str, Any] = {
                "estimator": scn.estimator,
                "name": "main",
                "vehicle_model": vehicle_file,
            }
            procs.start(
                "estimator", "run", "estimator", "--map", str(scn.map_path.resolve()), *_sets(est_set)
            )
            deadline = time.monotonic() + 60.0
            while not {"recorder", "estimator-main"} <= seen:
                if time.monotonic() > deadline or procs.dead():
                    raise RuntimeError(f"replay: recorder/estimator did not come up; see {out / 'logs'}")
                time.sleep(0.2)
            rp = procs.start(
                "replay",
                "replay",
                str(Path(recording).resolve()),
                "--exclude",
                "tagvio/*/vo/**",
                "--exclude",
                "tagvio/*/health/**",
                "--rate",
                str(rate),
            )
            rp.wait()
            time.sleep(1.5)
    finally:
        codes = procs.stop_all()
    wall = time.monotonic() - wall0
    notes = [
        f"Replay of {recording} into a fresh {scn.estimator_name} estimator at rate {rate} "
        f"({wall:.0f} s wall, exit codes {codes}). VO metrics: this estimator on the recorded "
        "detections; EKF and thesis metrics: the original flight. Latency is not meaningful "
        "for a replay (the stamps are the original capture times) and is left out.",
    ]
    timing = {"latency_ms": {"p50": None, "p99": None}}
    return report_from_recording(
        out / "recording.mcap", out, {**scn.info(), "name": scn.name}, timing=timing, notes=notes
    )
