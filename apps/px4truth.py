"""``python -m apps.px4truth``: PX4 SIH's ground truth on Zenoh as ``sim/truth`` (and a perfect VO).

PX4 SITL with SIH sends HIL_STATE_QUATERNION on its SIH display link (PX4 udp 19450 ->
19410; the px4-sitl backend raises it from 25 Hz to the SIH rate). This program listens there,
converts each message to a ``tagvio.Truth/1`` in the map frame (tagvio/px4truth.py) stamped
with its arrival time (PX4 leaves the message's time_usec 0; on loopback arrival is < 1 ms
after PX4 sent it, and the stream samples SIH's newest state, at most one 4 ms SIH step old)
and publishes it on ``tagvio/<v>/sim/truth``, where the camera service (source sim) renders
from it exactly as from our simulator.

``--vision-hz N`` also publishes the truth itself as the VisionPose ``vo/<name>`` at N Hz (the
"perfect estimator": the control of the PX4 experiments, services/px4bridge/README.md).
Health on ``tagvio/<v>/health/px4truth``: counters ``hil_in``, ``mav_bad``, ``vo_out``; state
``starting`` until the first message, ``degraded`` when none came for 1 s.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Sequence
from typing import Any

from tagvio import keys, wire
from tagvio.px4truth import SihFrame, truth_fields

log = logging.getLogger("apps.px4truth")

_PERFECT_VAR = (1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6)  # 1 mm, 1 mrad: EKF2 floors it at its noise params


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options."""
    ap = argparse.ArgumentParser(prog="python -m apps.px4truth", description=__doc__.split("\n\n")[0])
    ap.add_argument("--connection", default="udpin:127.0.0.1:19410", help="pymavlink connection string")
    ap.add_argument("--lat0", type=float, required=True, help="SIH_LOC_LAT0, deg")
    ap.add_argument("--lon0", type=float, required=True, help="SIH_LOC_LON0, deg")
    ap.add_argument("--alt0", type=float, required=True, help="SIH_LOC_H0, m")
    ap.add_argument("--origin", default="0,0,0", help="SIH's start point in the map: x,y,z (m)")
    ap.add_argument("--yaw0-deg", type=float, default=0.0, help="SIH's north axis in the map, deg about z")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE)
    ap.add_argument("--vision-hz", type=float, default=0.0, help="also publish truth as vo/<name> (0: off)")
    ap.add_argument("--vision-name", default="main")
    ap.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")
    return ap.parse_args(list(argv))


def vision_from_truth(truth: dict[str, Any], seq: int, source: str) -> dict[str, Any]:
    """The perfect estimator's VisionPose of one Truth (same stamp, pose and velocity)."""
    cov = [0.0] * 36
    for i, var in enumerate(_PERFECT_VAR):
        cov[i * 7] = var
    return {
        **wire.header("tagvio.VisionPose/1", stamp_ns=truth["stamp_ns"], seq=seq, source=source),
        "estimator": "truth",
        "valid": True,
        "p": truth["p"],
        "q": truth["q"],
        "v": truth["v"],
        "cov": cov,
        "quality": 100,
        "n_used": 0,
        "n_tags": 0,
        "reset_counter": 0,
        "compute_ms": 0.0,
        "candidates": [],
    }


def run(a: argparse.Namespace) -> int:
    """Relay until SIGTERM/SIGINT (or --duration)."""
    from pymavlink import mavutil

    from tagvio.bus import Bus

    ox, oy, oz = (float(x) for x in a.origin.split(","))
    frame = SihFrame(a.lat0, a.lon0, a.alt0, (ox, oy, oz), math.radians(a.yaw0_deg))
    conn = mavutil.mavlink_connection(a.connection, source_system=255, source_component=190)
    end = time.monotonic() + a.duration if a.duration > 0 else math.inf
    period_ns = int(1e9 / a.vision_hz) if a.vision_hz > 0 else 0
    next_vo = 0
    armed = False
    last_in = -math.inf
    with Bus("px4truth", vehicle=a.vehicle) as bus:
        bus.start_health()
        stats = bus.stats
        stats.set_state("starting")
        pub = bus.publisher(keys.truth(a.vehicle))
        vo_pub = bus.publisher(keys.vo(a.vehicle, a.vision_name)) if period_ns else None
        while time.monotonic() < end:
            try:
                m = conn.recv_match(type=["HIL_STATE_QUATERNION", "HEARTBEAT"], blocking=True, timeout=0.2)
            except (OSError, ValueError) as err:  # a bad datagram: counted, never fatal
                stats.count("mav_bad")
                log.debug("bad MAVLink: %s", err)
                continue
            now_ns = time.time_ns()
            if time.monotonic() - last_in > 1.0 and last_in > -math.inf:
                stats.set_state("degraded", "no HIL_STATE_QUATERNION for 1 s")
            if m is None:
                continue
            if m.get_type() == "HEARTBEAT":
                armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                continue
            last_in = time.monotonic()
            stats.set_state("ok")
            stats.count("hil_in")
            truth = {
                **wire.header("tagvio.Truth/1", stamp_ns=now_ns, seq=pub.next_seq(), source=bus.source),
                **truth_fields(frame, m.to_dict()),
                "armed": armed,
                "t_sim_ns": 0,
            }
            pub.put(truth)
            if vo_pub is not None and now_ns >= next_vo:
                next_vo = (now_ns // period_ns + 1) * period_ns
                vo_pub.put(vision_from_truth(truth, vo_pub.next_seq(), bus.source))
                stats.count("vo_out")
    conn.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    import signal
    import sys

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    a = parse_args(sys.argv[1:] if argv is None else argv)

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        return run(a)
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
