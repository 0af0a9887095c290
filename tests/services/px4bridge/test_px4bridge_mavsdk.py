"""An independent MAVLink implementation (MAVSDK's C++ core) decodes the bridge's ODOMETRY.

Real processes: the simulator (PX4-like autopilot) and px4bridge, joined by a small MAVLink
router thread that mirrors the link to MAVSDK (as mavlink-router would on a companion).
MAVSDK must see a PX4 autopilot to attach to the system: the sim's HEARTBEAT gives it one.
"""

from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

import pytest
from conftest import free_udp_port
from px4bridge_peer import Tap

from tagvio import keys, wire
from tagvio.bus import Bus

pytestmark = pytest.mark.slow

YAW = math.radians(30.0)
Q = [math.cos(YAW / 2), 0.0, 0.0, math.sin(YAW / 2)]
# rotation block diag(4, 4, 6)e-4 about map axes: roll/pitch isotropic, so a pure yaw leaves it
# unchanged in roll/pitch/yaw (an independent expectation for the Euler conversion)
COV = [0.0] * 36
for i, v in enumerate([1e-4, 2e-4, 3e-4, 4e-4, 4e-4, 6e-4]):
    COV[i * 6 + i] = v
COV[0 * 6 + 1] = COV[1 * 6 + 0] = 0.5e-4


def _pose(seq: int) -> dict[str, Any]:
    msg = wire.header("tagvio.VisionPose/1", stamp_ns=time.time_ns() - 15_000_000, seq=seq, source="est")
    msg.update(
        estimator="multitag",
        valid=True,
        p=[1.0, 1.0, -0.05],
        q=Q,
        v=[0.5, 0.0, 0.0],
        cov=COV,
        quality=77,
        n_used=6,
        n_tags=6,
        reset_counter=3,
        compute_ms=2.0,
        candidates=[],
    )
    return msg


def test_mavsdk_decodes_bridge_odometry(procs: Any) -> None:
    """Acceptance: MAVSDK decodes ODOMETRY with the documented frames, covariance, q order.

    1. sim process (MAVLink on free ports), px4bridge process (udpin), a router thread that
       mirrors both directions to MAVSDK (udpin); VisionPose at 20 Hz on Zenoh.
    2. MAVSDK: first_autopilot() finds the sim (MAV_AUTOPILOT_PX4); MavlinkDirect
       subscribe_message("ODOMETRY") collects messages of component 197 (ours).
    Result (from MAVSDK's JSON): frame_id 20 (LOCAL_FRD), child_frame_id 12 (BODY_FRD),
    estimator_type 2 (VISION); q = [w, x, y, z] as published; pose_covariance[0, 6, 11] =
    x/y/z variances, [1] = the xy covariance, [15, 18, 20] = roll/pitch/yaw variances;
    velocity = the map velocity in body axes; velocity_covariance[0] unknown (NaN -> null);
    reset_counter 3, quality 77; once timesync converged, time_usec is in the autopilot's
    boot-time clock (seconds since boot, not UNIX time). The sim's Health shows it received
    the ODOMETRY with no frame/estimator rejection.
    """
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirect

    sim_port, tap_port, bridge_port, mavsdk_port = (free_udp_port() for _ in range(4))
    got: list[dict[str, Any]] = []
    closers: list[Any] = []
    lock = threading.Lock()

    def on_odometry(msg: Any, *_: Any) -> None:
        if msg.component_id == 197:
            with lock:
                got.append(json.loads(msg.fields_json))

    with (
        Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk,
        Tap(tap_port, ("127.0.0.1", sim_port), ("127.0.0.1", bridge_port), ("127.0.0.1", mavsdk_port)),
        Bus("est") as bus,
    ):
        sdk.add_any_connection(f"udpin://127.0.0.1:{mavsdk_port}")
        healths: list[dict[str, Any]] = []
        bus.subscribe(
            keys.health("uav0", "px4bridge"), lambda m, k: healths.append(m), expect="tagvio.Health/1"
        )
        sim_health: list[dict[str, Any]] = []
        bus.subscribe(keys.health("uav0", "sim"), lambda m, k: sim_health.append(m), expect="tagvio.Health/1")
        procs.start(
            "run", "sim",
            "--set", f"mavlink_bind=127.0.0.1:{sim_port}",
            "--set", f"mavlink_remote=127.0.0.1:{tap_port}",
        )  # fmt: skip
        bridge = procs.start("run", "px4bridge", "--connection", f"udpin:127.0.0.1:{bridge_port}")
        system = sdk.first_autopilot(20.0)
        assert system is not None, "MAVSDK saw no PX4 autopilot"
        direct = MavlinkDirect(system)
        direct.subscribe_message("ODOMETRY", on_odometry)
        closers.append(direct.destroy)
        pub = bus.publisher(keys.vo("uav0", "main"))
        deadline = time.monotonic() + 20.0
        seq = 0
        while time.monotonic() < deadline:
            seq += 1
            pub.put(_pose(seq))
            time.sleep(0.05)
            with lock:
                if len(got) >= 20 and sum(1 for x in got if x["time_usec"] < 10**9) >= 10:
                    break
        assert bridge.poll() is None
        with lock:
            msgs = list(got)
        for close in closers:
            close()
        deadline = time.monotonic() + 5.0  # the sim's Health (1 Hz) catches up with its counters
        while time.monotonic() < deadline and (
            not sim_health or sim_health[-1]["counters"].get("mavlink.rx.ODOMETRY", 0) < 20
        ):
            time.sleep(0.1)
        sim_counters = sim_health[-1]["counters"] if sim_health else {}
    assert len(msgs) >= 20, (len(msgs), healths[-1:] if healths else None)
    m = msgs[-1]
    assert (m["frame_id"], m["child_frame_id"], m["estimator_type"]) == (20, 12, 2)
    assert m["q"] == pytest.approx(Q, abs=1e-6)
    assert [m["x"], m["y"], m["z"]] == pytest.approx([1.0, 1.0, -0.05], abs=1e-6)
    pc = m["pose_covariance"]
    assert len(pc) == 21
    assert [pc[0], pc[6], pc[11], pc[1]] == pytest.approx([1e-4, 2e-4, 3e-4, 0.5e-4], rel=1e-5)
    assert [pc[15], pc[18], pc[20]] == pytest.approx([4e-4, 4e-4, 6e-4], rel=1e-4)
    assert [m["vx"], m["vy"], m["vz"]] == pytest.approx(
        [0.5 * math.cos(YAW), -0.5 * math.sin(YAW), 0.0], abs=1e-6
    )
    assert m["velocity_covariance"][0] is None  # NaN = unknown, as MAVLink specifies
    assert m["rollspeed"] is None and m["reset_counter"] == 3 and m["quality"] == 77
    # Once converged, time_usec is in the sim's boot clock (< 1e9 us), not UNIX us (~1.8e15).
    # (Under heavy load the real-time sim can fall behind the wall clock, which the bridge sees
    # as a clock jump: it re-converges and meanwhile stamps UNIX time; so not every message.)
    mapped = [x for x in msgs if x["time_usec"] < 10**9]
    assert len(mapped) >= 10, [x["time_usec"] for x in msgs]
    # and the simulated autopilot (PX4's receive rules) accepted them as vision
    assert sim_counters.get("mavlink.rx.ODOMETRY", 0) >= 20, sim_counters
    assert not any("odometry_" in k for k in sim_counters), sim_counters
    print(
        f"MAVSDK decoded {len(msgs)} ODOMETRY from compid 197, {len(mapped)} in the autopilot clock; "
        f"last time_usec {m['time_usec']}"
    )
