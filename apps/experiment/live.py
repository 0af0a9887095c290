"""Live flights: the real services as processes over Zenoh and MAVLink, in real time.

``run_live`` builds a stack (apps.up: the same Supervisor as ``tagvio up``) with each
service's output in ``DIR/logs/<service>.log`` and the supervisor's own lines in
``DIR/logs/up.log``:

1. a private Zenoh router on a free loopback port (``TAGVIO_ZENOH_CONNECT`` points every
   other process at it, so nothing else on the machine sees the flight);
2. recorder (every key but the frames, into ``DIR/recording.mcap``), sim (the autopilot on
   a free UDP port pair), camera (source ``sim``), detector, estimator (``vo/main``),
   px4bridge (offboard enabled), each set from the scenario by
   :func:`apps.experiment.stackset.scenario_sets` (the demo uses the same function);
3. once each of them reports Health, offboard (``after:``; the trajectory, ``arm`` true,
   exits when done), and the scenario's ``faults`` (faults.py: kill -9 a service
   mid-flight, restart it) from then on.

``autopilot="px4-sitl"`` flies real PX4 SITL instead of the sim (px4sitl.py): PX4 starts
before the stack and stops after it, the ``px4truth`` relay replaces the sim, and with the
estimator ``truth`` (the perfect estimator) the camera, detector and estimator are left out.

When offboard exits, the stack lingers ``TAIL_S`` (landing and disarm), then every process
gets SIGINT/SIGTERM and the recording is analysed with ``apps.analysis.report_from_recording``
into the same files a lockstep run writes. Real time here means the flight takes the
trajectory's duration plus ~15 s.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

from apps.experiment.faults import Injector, describe, outcomes
from apps.experiment.px4sitl import VISION_CHAIN, Px4Backend
from apps.experiment.scenario import Scenario
from apps.experiment.stackset import scenario_sets, set_args
from apps.up import ServiceSpec, Stack, Supervisor
from tagvio.ports import free_tcp_port, free_udp_port

log = logging.getLogger("apps.experiment.live")

TAIL_S = 6.0
BEFORE_OFFBOARD = ("recorder", "sim", "camera", "detector", "estimator", "px4bridge")


def _spec(name: str, *args: str, after: tuple[str, ...] = (), service: str | None = None) -> ServiceSpec:
    """A service of a live run: never restarted by the supervisor (faults restart on purpose)."""
    return ServiceSpec(
        name=name, service=service or name, args=args, vehicle=None, restart="never", after=after
    )


def _supervisor(
    stack: Stack, out: Path, up_log: IO[str], on_start: Callable[[str], None] | None = None
) -> Supervisor:
    """The supervisor of a run: each service's output in ``out/logs/<name>.log``, its own in ``up_log``."""
    return Supervisor(stack, out=up_log, log_dir=out / "logs", on_start=on_start, color=False)


def _run(sup: Supervisor) -> None:
    """Run to the end (Ctrl-C stops the stack cleanly when this is the main thread)."""
    sup.run(install_signals=threading.current_thread() is threading.main_thread())


def _ended_by(sup: Supervisor, name: str) -> None:
    """A flight whose until-service (offboard) was killed for good ends as if it had exited."""
    if name == sup.stack.until_exit:
        sup.say(f"{name} killed for good: the flight ends without it")
        sup.until_reached()


def _not_started(sup: Supervisor, name: str, out: Path) -> RuntimeError:
    """The error of a run whose ``name`` never started: who did not report Health."""
    silent = [c.spec.name for c in sup.children if c.first_health is None and c.spec.name != name]
    return RuntimeError(f"live run: {name} never started; no Health from {silent}; see {out / 'logs'}")


def flight_stack(
    scn: Scenario, out: Path, *, record_images: bool = False, backend: Px4Backend | None = None
) -> tuple[Stack, str]:
    """The stack of a live flight of ``scn`` (private router and UDP ports); and its endpoint.

    With a PX4 ``backend`` the px4truth relay replaces the sim and the bridge talks to PX4.
    """
    sets, dropped = scenario_sets(scn, out)
    if dropped:
        log.warning("scenario keys no service takes (ignored): %s", ", ".join(dropped))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    extra: tuple[ServiceSpec, ...] = ()
    names: tuple[str, ...] = BEFORE_OFFBOARD[1:]
    if backend is None:
        udp_sim, udp_bridge = free_udp_port(), free_udp_port()
        sets["sim"].update(mavlink_bind=f"127.0.0.1:{udp_sim}", mavlink_remote=f"127.0.0.1:{udp_bridge}")
        sets["px4bridge"]["connection"] = f"udpin:127.0.0.1:{udp_bridge}"
    else:
        backend.router = endpoint
        sets["px4bridge"].update(backend.bridge_sets())
        skip = {"sim", *(VISION_CHAIN if backend.perfect else ())}
        names = tuple(n for n in names if n not in skip)
        extra = (
            ServiceSpec(
                name="px4truth", service="px4truth", command=backend.truth_command(), restart="never"
            ),
        )
    before = ("recorder", *(e.name for e in extra), *names)
    exclude = () if record_images else ("--exclude", "**/image")
    services = (
        _spec("recorder", "--out", str(out / "recording.mcap"), *exclude),
        *extra,
        *(_spec(n, *set_args(sets[n])) for n in names),
        _spec("offboard", *set_args(sets["offboard"]), after=before),
    )
    duration = _duration(scn)
    stack = replace(
        Stack.of(f"live flight of {scn.name}", services, router_listen=endpoint),
        until_exit="offboard",
        until_linger_s=TAIL_S,
        timeout_s=duration + 210.0,
    )
    return stack, endpoint


def _duration(scn: Scenario) -> float:
    from tagvio.trajectory import Trajectory

    return float(Trajectory(scn.trajectory_params()).duration)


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

    out = Path(out_dir).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    backend = Px4Backend(scn, out, px4_params, list(px4_set)) if autopilot == "px4-sitl" else None
    if backend is not None:
        backend.prepare()
    stack, endpoint = flight_stack(scn, out, record_images=record_images, backend=backend)
    wall0 = time.monotonic()
    stop_faults = threading.Event()
    started = threading.Event()

    def on_start(name: str) -> None:
        if name == "offboard" and not started.is_set():
            started.set()
            log.info("all services up after %.1f s; flying %s", time.monotonic() - wall0, scn.name)
            injector.start()

    with open(out / "logs" / "up.log", "a") as up_log:
        sup = _supervisor(stack, out, up_log, on_start)
        injector = Injector(scn.faults, sup.kill, sup.restart, stop_faults, gone=lambda n: _ended_by(sup, n))
        try:
            if backend is not None:
                backend.start()
            _run(sup)
        finally:
            stop_faults.set()
            if backend is not None:
                backend.stop()
    if "offboard" not in sup.exit_codes:
        raise _not_started(sup, "offboard", out)
    codes = dict(sup.exit_codes)
    wall = time.monotonic() - wall0
    notes = [
        f"Live run: real processes over Zenoh ({endpoint}) and MAVLink (UDP); "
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
        _rrd_from_recording(scn, out, scn.vehicle_file(out))
    return metrics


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
    'tagvio/*/vo/**' --exclude 'tagvio/*/health/**' --rate R`` once both report Health. The
    new recording holds the original detections, truth, setpoints and EKF, plus the new
    poses: its VO metrics are the second estimator's on identical detections (the EKF and
    thesis metrics are those of the original flight, whose EKF fused the first estimator's
    poses).
    """
    from apps.analysis import report_from_recording

    out = Path(out_dir).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    sets, _ = scenario_sets(scn, out)
    replay_argv: tuple[str, ...] = (
        sys.executable,
        "-m",
        "apps.cli",
        "replay",
        str(Path(recording).resolve()),
    )
    replay_argv += ("--exclude", "tagvio/*/vo/**", "--exclude", "tagvio/*/health/**", "--rate", str(rate))
    services = (
        _spec("recorder", "--out", str(out / "recording.mcap")),
        _spec("estimator", *set_args(sets["estimator"])),
        ServiceSpec(
            name="replay",
            service="replay",
            command=replay_argv,
            restart="never",
            after=("recorder", "estimator"),
        ),
    )
    stack = replace(
        Stack.of(f"replay of {recording}", services, router_listen=f"tcp/127.0.0.1:{free_tcp_port()}"),
        until_exit="replay",
        until_linger_s=1.5,
        timeout_s=3600.0,
    )
    wall0 = time.monotonic()
    with open(out / "logs" / "up.log", "a") as up_log:
        sup = _supervisor(stack, out, up_log)
        _run(sup)
    if "replay" not in sup.exit_codes:
        raise _not_started(sup, "replay", out)
    wall = time.monotonic() - wall0
    notes = [
        f"Replay of {recording} into a fresh {scn.estimator_name} estimator at rate {rate} "
        f"({wall:.0f} s wall, exit codes {sup.exit_codes}). VO metrics: this estimator on the recorded "
        "detections; EKF and thesis metrics: the original flight. Latency is not meaningful "
        "for a replay (the stamps are the original capture times) and is left out.",
    ]
    timing = {"latency_ms": {"p50": None, "p99": None}}
    return report_from_recording(
        out / "recording.mcap", out, {**scn.info(), "name": scn.name}, timing=timing, notes=notes
    )
