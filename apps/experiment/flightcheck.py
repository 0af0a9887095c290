"""Whether a simulated flight flew (a failed experiment whatever its metrics say, if not).

A run that never armed, never left the ground or never had a vision pose fails. Such a run still writes metrics.json (availability 0, an EKF error of metres, ...), and a
scenario written as DESIGN.md allows can silently produce one: a vehicle whose camera sees no
whole tag on the ground has no vision position, so no EKF position, so no offboard start,
and it sits on the floor until the trajectory ends. ``tagvio experiment`` exits non-zero
with the message of :func:`flight_failure` (cause and fix) instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

MIN_CLIMB_M = 0.1  # less than this above the start height is "never left the ground"

_GEAR_FIX = (
    "give the vehicle a landing-gear height at which its camera sees whole tags on the ground "
    "(dynamics.ground_clearance_m in the vehicle file: qr01 ships 0.25 m, hr01 0.35 m), "
    "or stand it over the map with `launch: [x, y]`"
)


def flight_failure(name: str, metrics: Mapping[str, Any], truth: Sequence[Mapping[str, Any]]) -> str | None:
    """The cause and fix of a flight that did not fly, or None when it flew.

    Args:
        name: the scenario (named in the message).
        metrics: the run's metrics.json dict (frames, poses, availability).
        truth: the simulator's Truth/1 messages in time order (``armed``, ``p`` z-down).
    """
    poses, frames = metrics.get("poses", 0), metrics.get("frames", 0)
    head = f"tagvio experiment: {name}:"
    if not truth:
        return f"{head} the recording has no simulator truth: cannot tell whether the vehicle flew"
    if not any(bool(m.get("armed")) for m in truth):
        return (
            f"{head} the vehicle never armed ({poses} vision poses in {frames} frames): the offboard "
            f"start needs a vision position while it stands on the ground. Fix: {_GEAR_FIX}"
        )
    z = [float(m["p"][2]) for m in truth]
    climb = z[0] - min(z)
    if climb < MIN_CLIMB_M:
        return (
            f"{head} the vehicle armed but never left the ground (it rose {climb:.2f} m). Fix: check "
            "the trajectory's StartingPoint (z is down: -0.8 is 0.8 m up) and the vehicle's thrust "
            "(dynamics.thrust_coeff, motor_omega_max_rad_s against mass_kg)"
        )
    if not metrics.get("availability"):
        return (
            f"{head} the vehicle flew but no camera frame gave a vision pose (availability 0, "
            f"{frames} frames). Fix: check that the map, the camera and the estimator belong "
            "together (`tagvio estimate --detections recording.mcap ...` counts the frames "
            "without a pose by reason)"
        )
    return None
