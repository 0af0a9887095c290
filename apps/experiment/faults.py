"""Fault injection in live flights: ``kill -9`` a service mid-flight, restart it, measure.

A scenario's optional ``faults`` list (live runs only; a lockstep run has no processes)::

    faults:
      - {at_s: 9.0, kill: detector, restart_after_s: 0.5}   # seconds after the offboard start
      - {at_s: 14.0, kill: px4bridge}                       # restart_after_s: 0.5 by default

``kill`` is one of the vision chain's services (camera, detector, estimator, px4bridge) or
``offboard`` (the setpoint source: the bridge stops streaming and the autopilot's offboard-loss
failsafe acts); ``restart_after_s: null`` leaves it dead (the autopilot's own failsafes then
decide; an offboard killed for good ends the flight, after the landing linger). The
flight's recording says what each fault did (:func:`outcomes`): how long vision was gone,
how soon after the restart the first pose arrived, and the autopilot's position error
against truth around the fault, next to the same error just before it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tagvio import keys
from tagvio.errors import ConfigError

F = list[float]
KILLABLE = ("camera", "detector", "estimator", "px4bridge", "offboard")
OUTPUT = {
    "offboard": keys.setpoint(),
    "camera": keys.detections(),  # frames are not recorded: the first detections say they flow
    "detector": keys.detections(),
    "estimator": keys.vo(name="main"),
    "px4bridge": keys.ekf_odometry(),  # what the bridge publishes from the autopilot's telemetry
}
AFTER_S = 3.0
"""The window after the restart in which the autopilot's error is reported."""


@dataclass(frozen=True)
class Fault:
    """kill -9 ``service`` at ``at_s`` after the offboard start; restart after ``restart_after_s``."""

    at_s: float
    kill: str
    restart_after_s: float | None = 0.5


def parse_faults(v: Any, where: str) -> tuple[Fault, ...]:
    """The ``faults`` entry of a scenario (None -> no faults); ConfigError naming the entry."""
    if v is None:
        return ()
    if not isinstance(v, list):
        raise ConfigError(f"{where}: faults must be a list of {{at_s, kill, restart_after_s}}")
    out = []
    for i, f in enumerate(v):
        if (
            not isinstance(f, dict)
            or set(f) - {"at_s", "kill", "restart_after_s"}
            or not {"at_s", "kill"} <= set(f)
        ):
            raise ConfigError(f"{where}: faults[{i}]: expected {{at_s, kill[, restart_after_s]}}, got {f!r}")
        if f["kill"] not in KILLABLE:
            raise ConfigError(f"{where}: faults[{i}].kill: {f['kill']!r} is not one of {', '.join(KILLABLE)}")
        at, again = f["at_s"], f.get("restart_after_s", 0.5)
        if not isinstance(at, int | float) or isinstance(at, bool) or not math.isfinite(at) or at < 0:
            raise ConfigError(f"{where}: faults[{i}].at_s must be a number of seconds >= 0")
        if again is not None and (
            not isinstance(again, int | float)
            or isinstance(again, bool)
            or not math.isfinite(again)
            or again < 0
        ):
            raise ConfigError(f"{where}: faults[{i}].restart_after_s must be seconds >= 0 or null")
        out.append(Fault(float(at), str(f["kill"]), None if again is None else float(again)))
    return tuple(sorted(out, key=lambda x: x.at_s))


class Injector(threading.Thread):
    """Carries out the faults against running processes, from ``start()`` on; logs each event."""

    def __init__(
        self,
        faults: Sequence[Fault],
        kill: Callable[[str], None],
        restart: Callable[[str], None],
        stop: threading.Event,
        gone: Callable[[str], None] = lambda _name: None,
    ) -> None:
        """``gone(name)`` is called after a kill that no restart follows."""
        super().__init__(name="fault-injector", daemon=True)
        self.faults = list(faults)
        self._kill, self._restart, self._halt, self._gone = kill, restart, stop, gone
        self.events: list[dict[str, Any]] = []

    def run(self) -> None:
        """Sleep to each fault, SIGKILL, sleep, restart (unless stopped meanwhile)."""
        t0 = time.monotonic()
        for f in self.faults:
            if self._halt.wait(max(0.0, t0 + f.at_s - time.monotonic())):
                return
            ev: dict[str, Any] = {"service": f.kill, "at_s": f.at_s, "kill_ns": time.time_ns()}
            self._kill(f.kill)
            self.events.append(ev)
            if f.restart_after_s is None:
                self._gone(f.kill)
                continue
            if self._halt.wait(f.restart_after_s):
                continue
            ev["restart_ns"] = time.time_ns()
            self._restart(f.kill)


def _err_max(
    ekf: Sequence[tuple[int, F]], truth_t: np.ndarray, truth_p: np.ndarray, lo: int, hi: int
) -> float | None:
    rows = [(t, p) for t, p in ekf if lo <= t <= hi]
    if not rows or len(truth_t) < 2:
        return None
    t = np.array([r[0] for r in rows], dtype=np.int64)
    p = np.array([r[1] for r in rows], dtype=np.float64)
    ok = (t >= truth_t[0]) & (t <= truth_t[-1])
    if not ok.any():
        return None
    ref = np.stack([np.interp(t[ok], truth_t, truth_p[:, k]) for k in range(3)], axis=1)
    return float(np.linalg.norm(p[ok] - ref, axis=1).max())


def outcomes(
    rec: Mapping[str, list[tuple[int, dict[str, Any]]]], events: Sequence[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """What each fault did, from a flight's recording (``apps.analysis.load_recording``).

    Per event: ``vo_gap_s`` (last valid VisionPose captured before the kill to the first one
    captured after it; about 0 when px4bridge is killed: the estimator goes on, the poses
    just do not reach the autopilot), ``first_output_s`` (restart to the restarted service's
    first recorded output, OUTPUT), ``first_pose_after_restart_s`` (restart to the arrival of
    the first valid VisionPose captured after the kill), ``ekf_err_max_m`` (the autopilot's
    position error against truth from the kill to AFTER_S after the restarted service is back,
    its first output, or else after the restart or the kill: px4bridge is the only path of
    ekf/odometry, so a window that ended before it was back would hold no EKF sample at all)
    next to ``ekf_err_max_before_m`` (the same length of time just before the kill), the
    sim's failsafes in that window, and for px4bridge ``vision_back_s`` (restart to its first
    recorded Health with a rate of ODOMETRY sent: vision reaches the autopilot again, up to a
    Health period late; a restarted bridge first finds the link and its clock, so this comes
    after its first output).
    """
    vo = [(m["stamp_ns"], t) for t, m in rec.get(keys.vo(name="main"), []) if m.get("valid")]
    ekf = [(int(m["stamp_ns"]), [float(x) for x in m["p"]]) for _, m in rec.get(keys.ekf_odometry(), [])]
    tr = sorted((int(m["stamp_ns"]), m["p"]) for _, m in rec.get(keys.truth(), []))
    truth_t = np.array([t for t, _ in tr], dtype=np.int64)
    truth_p = np.array([p for _, p in tr], dtype=np.float64).reshape(-1, 3)
    sim_health = rec.get(keys.health(service="sim"), [])
    out = []
    for ev in events:
        k = int(ev["kill_ns"])
        r = ev.get("restart_ns")
        back_s = _first_after(rec.get(OUTPUT[ev["service"]], []), r)
        back = (int(r) if r is not None else k) + round((back_s or 0.0) * 1e9)
        end = back + round(AFTER_S * 1e9)
        before = max((s for s, _ in vo if s <= k), default=None)
        after = min(((s, t) for s, t in vo if s > k), default=None)
        res: dict[str, Any] = {
            "service": ev["service"],
            "at_s": ev["at_s"],
            "restarted": r is not None,
            "kill_ns": k,
            "restart_ns": None if r is None else int(r),
            "vo_gap_s": round((after[0] - before) / 1e9, 3) if after and before else None,
            "first_output_s": back_s,
            "first_pose_after_restart_s": (
                round((after[1] - int(r)) / 1e9, 3) if after and r is not None and after[1] > int(r) else None
            ),
            "vision_back_s": _vision_back(rec, r) if ev["service"] == "px4bridge" else None,
            "ekf_err_max_m": _r(_err_max(ekf, truth_t, truth_p, k, end)),
            "ekf_err_max_before_m": _r(_err_max(ekf, truth_t, truth_p, k - (end - k), k)),
            "failsafes": sorted(
                {
                    str(m.get("message"))
                    for t, m in sim_health
                    if k <= t <= end and m.get("state") == "degraded"
                }
            ),
        }
        out.append(res)
    return out


def _vision_back(rec: Mapping[str, list[tuple[int, dict[str, Any]]]], restart_ns: int | None) -> float | None:
    """Restart to the first px4bridge Health after it with ODOMETRY going out (None: none)."""
    if restart_ns is None:
        return None
    sent = [
        t
        for t, m in rec.get(keys.health(service="px4bridge"), [])
        if t > int(restart_ns) and (m.get("rates_hz") or {}).get("odometry_out", 0) > 0
    ]
    return round((min(sent) - int(restart_ns)) / 1e9, 3) if sent else None


def _first_after(msgs: Sequence[tuple[int, dict[str, Any]]], restart_ns: int | None) -> float | None:
    if restart_ns is None:
        return None
    t = min((lt for lt, _ in msgs if lt > int(restart_ns)), default=None)
    return None if t is None else round((t - int(restart_ns)) / 1e9, 3)


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 4)


def describe(res: Mapping[str, Any]) -> str:
    """One line of the report for one fault's outcome."""
    again = "restarted" if res["restarted"] else "not restarted"
    return (
        f"Fault: kill -9 {res['service']} at {res['at_s']:.1f} s, {again}: its first output "
        f"{res['first_output_s']} s after the restart"
        + (f", vision to the autopilot {res['vision_back_s']} s after it" if res.get("vision_back_s") else "")
        + f"; poses gone for {res['vo_gap_s']} s; "
        f"EKF error max {res['ekf_err_max_m']} m around the fault ({res['ekf_err_max_before_m']} m "
        f"before it); sim failsafes: {', '.join(res['failsafes']) or 'none'}."
    )
