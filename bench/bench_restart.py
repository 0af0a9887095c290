"""Recovery after ``kill -9``: how long from restarting a service until the autopilot fuses vision.

The live stack of tests/robustness/livestack.py (real processes, a private Zenoh router, the
sim's MAVLink through a relay that timestamps every ODOMETRY): for each of detector,
estimator, camera and px4bridge, ``repeats`` times: SIGKILL, 0.5 s outage, restart, then from
the Popen: the service's first output (Detections, VisionPose, CameraInfo, ODOMETRY), the
first ODOMETRY the bridge sends, and the first vision sample the sim's EKF fused (its x
variance drops). Medians and worst cases per service. The robustness issue's goal: the stack
recovers within 1 s of the restart.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "tests"), str(REPO / "tests" / "robustness")]
from conftest import Procs, private_router  # noqa: E402
from livestack import down, fault, up  # noqa: E402

SERVICES = ("detector", "estimator", "camera", "px4bridge")
FIELDS = {
    "output_s": "restart_to_service_output_s",
    "odometry_s": "restart_to_first_odometry_s",
    "fused_s": "restart_to_fused_s",
}


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"runs": len(runs)}
    for short, key in FIELDS.items():
        vals = [float(r[key]) for r in runs]
        out[f"{short}_median"] = round(statistics.median(vals), 3)
        out[f"{short}_max"] = round(max(vals), 3)
    out["odometry_during_outage_max"] = max(int(r["odometry_during_outage"]) for r in runs)
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Per service: medians and maxima of restart -> output / ODOMETRY / fused, in seconds."""
    repeats = 2 if quick else 5
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="tagvio-bench-restart-") as tmp, private_router() as endpoint:
        procs = Procs({**os.environ, "TAGVIO_ZENOH_CONNECT": endpoint, "PYTHONUNBUFFERED": "1"})
        before = os.environ.get("TAGVIO_ZENOH_CONNECT")
        os.environ["TAGVIO_ZENOH_CONNECT"] = endpoint  # the Observer's own session
        try:
            st, obs = up(procs, Path(tmp))
        finally:
            if before is None:
                os.environ.pop("TAGVIO_ZENOH_CONNECT")
            else:
                os.environ["TAGVIO_ZENOH_CONNECT"] = before
        try:
            for name in SERVICES:
                runs = []
                for _ in range(repeats):
                    runs.append(fault(st, obs, name, outage_s=0.5))
                    time.sleep(1.5)  # the sim re-converges, the restarted service settles
                results[name] = _summary(runs)
        finally:
            down(st, obs)
    fused = [results[s]["fused_s_median"] for s in SERVICES]
    results["worst_fused_s_median"] = max(fused)
    results["worst_fused_s_max"] = max(results[s]["fused_s_max"] for s in SERVICES)
    return results


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    lines = [
        "kill -9, 0.5 s, restart; seconds from the restart (median / max of "
        f"{r[SERVICES[0]]['runs']}): service output | bridge ODOMETRY | fused by the sim",
    ]
    for s in SERVICES:
        x = r[s]
        lines.append(
            f"  {s:10s} {x['output_s_median']:.2f} / {x['output_s_max']:.2f} | "
            f"{x['odometry_s_median']:.2f} / {x['odometry_s_max']:.2f} | "
            f"{x['fused_s_median']:.2f} / {x['fused_s_max']:.2f}   "
            f"(ODOMETRY during the outage: {x['odometry_during_outage_max']})"
        )
    lines.append(
        f"  worst service: fused {r['worst_fused_s_median']:.2f} s median, {r['worst_fused_s_max']:.2f} s max"
    )
    return lines


if __name__ == "__main__":
    import json

    res = run(quick="--quick" in sys.argv)
    print(json.dumps(res, indent=2) if "--json" in sys.argv else "\n".join(table(res)))
