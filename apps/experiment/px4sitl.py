"""The ``px4-sitl`` autopilot of live experiments: real PX4 v1.17 SITL (SIH) instead of our sim.

``tagvio experiment SCENARIO --live --autopilot px4-sitl`` (and ``tagvio demo --autopilot
px4-sitl``) fly the same stack as ``--live`` (camera from ``sim/truth``, detector, estimator,
px4bridge, offboard, recorder) against PX4 SITL started from ``PX4_SITL_DIR``:

- PX4 runs in a fresh working directory (apps/px4sitl.py) with airframe 10040 (SIH quadrotor)
  and our parameter file (default ``configs/px4/<vehicle>-sih.params``; ``--px4-set NAME=VALUE``
  adds or overrides, for the experiments of services/px4bridge/README.md), applied at boot;
- ground truth: SIH's HIL_STATE_QUATERNION is raised to 250 Hz on its display link and
  relayed as ``sim/truth`` by apps/px4truth.py, so the camera renders from PX4's physics.
  The map frame is SIH's NED turned by the trajectory's start yaw and shifted to the launch
  point; SIH's ground lies ``ground_clearance_m`` (the vehicle file's) below the tag mat, the
  height at which our sim's vehicle stands on its legs, so the camera sees tags when landed;
- the estimator ``truth`` (``--estimator truth``) is the perfect estimator: no camera, detector
  or estimator; the relay publishes the truth as the VisionPose at the camera rate (the
  control of every PX4 experiment);
- the analysis uses PX4's exact truth from its ULog (``vehicle_local_position_groundtruth``,
  ``vehicle_attitude_groundtruth``: floats, 250 Hz, instead of the 1 cm lat/lon steps of the
  MAVLink relay), put on the UNIX clock with the bridge's timesync (each recorded
  ``ekf/odometry`` carries PX4's time_usec and its UNIX stamp), and adds PX4's own view
  (apps/experiment/px4ulog.py) to report.md and ``metrics.json["px4"]``.

SIH is PX4's own code end to end (sensors, noise, physics) and needs nothing from us but the
truth relay; its costs: real time only (this machine's load reaches the flight), a 1 cm truth
on MAVLink (the camera renders from it: about 3 mm of VO noise) and SIH's IMU, 5-10x noisier
than a real vehicle's (services/px4bridge/README.md). The other PX4 backend,
``--autopilot px4-hil`` (px4hil.py), flies PX4 on OUR vehicle and IMU through
simulator_mavlink in lockstep: exact truth, load-independent, the acceptance flights.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from apps.px4sitl import ONBOARD_REMOTE_PORT, SIH_DISPLAY_LOCAL_PORT, SIH_DISPLAY_REMOTE_PORT, Px4Sitl
from apps.px4zenoh import V117_PARAMS, ZENOH_PARAMS, write_zenoh_config
from tagvio import keys
from tagvio.errors import ConfigError
from tagvio.px4params import Param, load_params
from tagvio.px4truth import SihFrame

REPO = Path(__file__).resolve().parents[2]
PERFECT_ESTIMATOR = "truth"
# SIH's home (float32 parameters: the values SIH computes with, to the last bit).
SIH_HOME = {"SIH_LOC_LAT0": 47.397742, "SIH_LOC_LON0": 8.545594, "SIH_LOC_H0": 489.4}
HIL_RATE_HZ = 250
VISION_CHAIN = ("camera", "detector", "estimator")
"""Left out with the perfect estimator (the truth relay publishes the VisionPose)."""
# PX4's Timesync (src/lib/timesync) uses a remote stamp only after CONVERGENCE_WINDOW = 500
# accepted round trips; before that it replaces ODOMETRY.time_usec by the arrival time. At
# PX4's default TIMESYNC rate (10 Hz) that is 50 s after the bridge starts answering; the
# backend raises the onboard link's TIMESYNC stream to 100 Hz and the bridge holds the offboard
# handshake until it has answered 500 (px4bridge offboard_require_timesync_answers).
PX4_TIMESYNC_CONVERGED = 500
TIMESYNC_RATE_HZ = 100
ONBOARD_LOCAL_PORT = 14580


def default_params_file(vehicle: str) -> Path:
    """configs/px4/<vehicle>-sih.params (qr01 for a vehicle file path)."""
    name = vehicle if (REPO / "configs" / "px4" / f"{vehicle}-sih.params").exists() else "qr01"
    return REPO / "configs" / "px4" / f"{name}-sih.params"


def parse_sets(items: list[str]) -> list[Param]:
    """``NAME=VALUE`` strings as Params (integers without a dot are INT32, others REAL32)."""
    out = []
    for it in items:
        name, sep, value = it.partition("=")
        if not sep or not name:
            raise ConfigError(f"--px4-set {it!r}: expected NAME=VALUE")
        try:
            v = float(value)
        except ValueError as err:
            raise ConfigError(f"--px4-set {it!r}: {value!r} is not a number") from err
        is_int = "." not in value and "e" not in value.lower()
        out.append(Param(name.upper(), v, 6 if is_int else 9))
    return out


def merged(base: list[Param], extra: list[Param]) -> list[Param]:
    """``base`` with ``extra`` overriding same-named entries, then added."""
    over = {p.name: p for p in extra}
    return [over.pop(p.name, p) for p in base] + list(over.values())


def _f32(x: float) -> float:
    return float(np.float32(x))


@dataclass
class Px4Backend:
    """PX4 SITL + truth relay for one live flight (start before the stack, finish after)."""

    scn: Any
    out: Path
    params_file: Path | None = None
    sets: list[str] = field(default_factory=list)
    sitl: Px4Sitl | None = None
    frame: SihFrame | None = None
    router: str = ""
    """the flight's Zenoh router (set by the stack): PX4 joins it with transport zenoh."""

    @property
    def transport(self) -> str:
        """px4bridge's transport for this flight (the scenario's px4bridge.transport)."""
        return str(self.scn.px4bridge.get("transport", "mavlink"))

    @property
    def perfect(self) -> bool:
        """True for the perfect-estimator control flight."""
        return bool(self.scn.estimator_name == PERFECT_ESTIMATOR)

    def sitl_dir(self) -> str:
        """The PX4 SITL directory flown (for the report)."""
        return str(self.sitl.sitl_dir) if self.sitl is not None else "?"

    def params(self) -> list[Param]:
        """Our file + SIH's home + the --px4-set overrides."""
        f = self.params_file or default_params_file(self.scn.vehicle)
        home = [Param(k, v, 9) for k, v in SIH_HOME.items()]
        if self.transport == "zenoh":
            guard = self.scn.px4bridge.get("zenoh_payload_guard", "v1.17.0") == "v1.17.0"
            home += [*ZENOH_PARAMS, *(V117_PARAMS if guard else ())]
        return merged(merged(load_params(f), home), parse_sets(self.sets))

    def sih_frame(self, vehicle_file: str, start_xy: tuple[float, float], yaw: float) -> SihFrame:
        """Where SIH's NED lies in the map (see the module docstring)."""
        import yaml

        from tagvio.vehicle import resolve_vehicle_path

        doc = yaml.safe_load(resolve_vehicle_path(vehicle_file).read_text()) or {}
        clearance = float((doc.get("dynamics") or {}).get("ground_clearance_m", 0.05))
        return SihFrame(
            _f32(SIH_HOME["SIH_LOC_LAT0"]),
            _f32(SIH_HOME["SIH_LOC_LON0"]),
            _f32(SIH_HOME["SIH_LOC_H0"]),
            (start_xy[0], start_xy[1], -clearance),
            yaw,
        )

    def prepare(self) -> None:
        """The SIH frame from the scenario (launch point, start yaw, vehicle's ground clearance)."""
        traj = self.scn.trajectory_params()
        start = self.scn.launch or (float(traj.StartingPoint[0]), float(traj.StartingPoint[1]))
        self.frame = self.sih_frame(self.scn.vehicle_file(self.out), start, float(traj.yaw))
        (self.out / "px4.params").write_text("\n".join(f"{p.name}\t{p.text()}" for p in self.params()) + "\n")

    def bridge_sets(self) -> dict[str, Any]:
        """px4bridge settings: PX4's onboard link, and wait for PX4's own timesync before offboard.

        Transport zenoh: nothing to wait for (PX4 converts no stamp there; the bridge holds poses
        until its own clock map is trusted) and no MAVLink link.
        """
        if self.transport == "zenoh":
            # SITL's lockstep clock runs 0.5-5 % slow of ours under load: probe at 100 Hz so that
            # the window (1 s) follows the drift (the MAVLink path has PX4's 100 Hz TIMESYNC)
            return {"transport": "zenoh", "timesync_hz": 100.0}
        return {
            "connection": f"udpin:127.0.0.1:{ONBOARD_REMOTE_PORT}",
            "offboard_require_timesync_answers": PX4_TIMESYNC_CONVERGED,
        }

    def truth_command(self) -> tuple[str, ...]:
        """The argv of the truth relay (apps/px4truth.py), with the perfect VO when ``perfect``."""
        fr = self.frame
        assert fr is not None, "prepare() first"
        args = [
            "--connection",
            f"udpin:127.0.0.1:{SIH_DISPLAY_REMOTE_PORT}",
            "--lat0",
            repr(fr.lat0_deg),
            "--lon0",
            repr(fr.lon0_deg),
            "--alt0",
            repr(fr.alt0_m),
            "--origin",
            ",".join(repr(float(x)) for x in fr.origin),
            "--yaw0-deg",
            repr(math.degrees(fr.yaw0_rad)),
        ]
        if self.perfect:
            args += ["--vision-hz", str(self.scn.rate_hz)]
        return (sys.executable, "-m", "apps.px4truth", *args)

    def start(self) -> None:
        """Start PX4 with our parameters; raise its truth and TIMESYNC streams."""
        self.sitl = Px4Sitl(self.params())
        if self.transport == "zenoh":
            write_zenoh_config(self.sitl.workdir, self.router)
        self.sitl.start()
        u = str(SIH_DISPLAY_LOCAL_PORT)
        self.sitl.shell("mavlink", "stream", "-r", str(HIL_RATE_HZ), "-s", "HIL_STATE_QUATERNION", "-u", u)
        self.sitl.shell("mavlink", "stream", "-r", "0", "-s", "HIL_ACTUATOR_CONTROLS", "-u", u)
        onboard = str(ONBOARD_LOCAL_PORT)
        self.sitl.shell("mavlink", "stream", "-r", str(TIMESYNC_RATE_HZ), "-s", "TIMESYNC", "-u", onboard)

    def stop(self) -> None:
        """Shut PX4 down (px4-shutdown, then kill) and keep its ULog and console in ``out``."""
        if self.sitl is None:
            return
        self.sitl.finish(self.out)

    # -- analysis -------------------------------------------------------------------------------

    def report(self, info: dict[str, Any], notes: list[str]) -> dict[str, Any]:
        """Analyse the recording with the ULog's exact truth; metrics.json, report.md, plots."""
        from apps.analysis import FlightData, analyse, load_recording, write_outputs
        from apps.experiment.px4ulog import (
            hover_peak_to_peak,
            px4_view,
            px4_view_markdown,
            ulog_truth,
            write_ekf2_plot,
        )

        per_key = load_recording(self.out / "recording.mcap")
        ulog = self.out / "px4.ulg"
        if ulog.exists() and self.frame is not None:
            cmap = clock_map(per_key)
            if cmap is not None:
                per_key[keys.truth()] = ulog_truth(ulog, self.frame, cmap)
                notes.append(
                    "Truth: PX4's own (ULog vehicle_local_position_groundtruth / _attitude_groundtruth, "
                    "250 Hz), put on the UNIX clock with the bridge's timesync (PX4's clock ran at "
                    f"{_rate(cmap):.4f} x the wall clock on average)."
                )
        data = FlightData.from_messages(per_key)
        metrics = analyse(data, info=info)
        view = px4_view(ulog, self.frame) if ulog.exists() and self.frame is not None else {}
        metrics["px4"] = {"hover_p2p_cm": hover_peak_to_peak(data), **view}
        notes.append(px4_view_markdown(metrics["px4"]))
        if ulog.exists() and write_ekf2_plot(ulog, self.out / "plots" / "px4_ekf2.png") is not None:
            notes.append("PX4 EKF2 over the flight: ![px4 ekf2](plots/px4_ekf2.png)")
        write_outputs(data, metrics, self.out, notes=notes)
        return metrics


def _rate(cmap: tuple[np.ndarray, np.ndarray]) -> float:
    """PX4's clock rate relative to the wall clock over the flight."""
    h, d = cmap
    return float((h[-1] - h[0]) / ((h[-1] + d[-1]) - (h[0] + d[0])))


def clock_map(per_key: dict[str, list[tuple[int, dict[str, Any]]]]) -> tuple[np.ndarray, np.ndarray] | None:
    """(hrt_ns, offset_ns) knots: UNIX ns = hrt + interp(hrt, knots), from the recorded ekf/odometry.

    Each Odometry carries PX4's time_usec and the UNIX stamp the bridge mapped it to with its
    timesync. Knots, not one offset: PX4 SITL's clock is SIH's lockstep clock, which runs
    0.5-3 % slow of the wall clock on this loaded machine, at a rate that changes with the load;
    a running median over 21 samples (~0.7 s) takes out the mapping's jitter.
    """
    odo = per_key.get(keys.ekf_odometry(), [])
    pairs = sorted(
        (int(m["time_usec"]) * 1000, int(m["stamp_ns"])) for _, m in odo if int(m.get("time_usec", 0)) > 0
    )
    if len(pairs) < 21:
        return None
    hrt = np.array([p[0] for p in pairs], dtype=np.int64)
    d = np.array([p[1] - p[0] for p in pairs], dtype=np.int64)
    k = 10
    padded = np.concatenate([np.full(k, d[0]), d, np.full(k, d[-1])])
    smooth = np.array([np.median(padded[i : i + 2 * k + 1]) for i in range(len(d))])
    return hrt.astype(np.float64), smooth
