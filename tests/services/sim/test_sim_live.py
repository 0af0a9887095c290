"""The simulator as a process: Truth on Zenoh, MAVLink over UDP, seen by MAVSDK.

An independent MAVLink implementation (MAVSDK's C++ core, PyPI ``mavsdk``) must see a
PX4 autopilot and read its position and attitude. The loop is closed through processes:
Truth from the sim (Zenoh) -> this test -> ODOMETRY over UDP (pymavlink) -> the sim's EKF
-> LOCAL_POSITION_NED / ATTITUDE_QUATERNION -> MAVSDK on the GCS link.
"""

from __future__ import annotations

import math
import signal
import threading
import time

import numpy as np
import pytest
from conftest import free_udp_port
from pymavlink import mavutil

from tagvio import keys
from tagvio.bus import Bus


@pytest.mark.slow
def test_mavsdk_sees_px4_and_reads_position_and_attitude(procs) -> None:
    """1. Start ``tagvio run sim`` with an onboard link and a GCS link on free ports.
    2. Read Truth from Zenoh; send it back as ODOMETRY (VISION, LOCAL_FRD) at ~30 Hz.
    3. MAVSDK (GROUND_STATION) on the GCS link: first_autopilot finds it, the autopilot
       type is PX4, flight mode HOLD, landed; position and attitude telemetry arrive.
    Result: MAVSDK's position equals the sim's truth within 3 cm, attitude within 1 deg;
    SIGTERM stops the sim with exit code 0.
    """
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    ob_local, ob_remote, gcs_local, gcs_remote = (free_udp_port() for _ in range(4))
    sim = procs.start(
        "run", "sim",
        "--set", f"mavlink_bind=127.0.0.1:{ob_local}", "--set", f"mavlink_remote=127.0.0.1:{ob_remote}",
        "--set", f"gcs_bind=127.0.0.1:{gcs_local}", "--set", f"gcs_remote=127.0.0.1:{gcs_remote}",
    )  # fmt: skip
    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ob_remote}", source_system=1, source_component=197)
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    telemetry = None
    try:
        with Bus("test-sim-live") as bus:
            truth_sub = bus.subscribe_latest(keys.truth(), expect="tagvio.Truth/1")
            truth = truth_sub.recv(timeout=30.0)
            assert truth is not None, "no Truth from the sim"
            hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=10.0)
            assert hb is not None and hb.autopilot == 12
            assert m.add_any_connection(f"udpin://127.0.0.1:{gcs_remote}").name == "SUCCESS"
            system = m.first_autopilot(15.0)
            assert system is not None, "MAVSDK found no autopilot"
            assert system.autopilot_type().name == "PX4"
            telemetry = Telemetry(system)
            got: dict[str, tuple[float, ...]] = {}
            lock = threading.Lock()

            def on_pos(pv, *_) -> None:
                with lock:
                    got["p"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)

            def on_q(q, *_) -> None:
                with lock:
                    got["q"] = (q.w, q.x, q.y, q.z)

            h_pos = telemetry.subscribe_position_velocity_ned(on_pos)
            h_q = telemetry.subscribe_attitude_quaternion(on_q)
            deadline = time.monotonic() + 4.0
            while time.monotonic() < deadline:  # close the loop: truth back as vision
                t = truth_sub.recv(timeout=1.0) or truth
                truth = t
                cov = [math.nan] * 21
                cov[0] = cov[6] = cov[11] = 1e-4
                link.mav.odometry_send(
                    t["stamp_ns"] // 1000, 20, 12, *t["p"], list(t["q"]),
                    *[math.nan] * 6, cov, [math.nan] * 21, 0, 2, 100,
                )  # fmt: skip
                time.sleep(0.033)
            time.sleep(0.3)
            with lock:
                p, q = np.array(got["p"]), np.array(got["q"])
            telemetry.unsubscribe_position_velocity_ned(h_pos)
            telemetry.unsubscribe_attitude_quaternion(h_q)
            mode = telemetry.flight_mode().name
            landed = telemetry.landed_state().name
            print(f"MAVSDK: position {p}, q {q}, mode {mode}, landed {landed}; truth {truth['p']}")
            assert np.linalg.norm(p - np.array(truth["p"])) < 0.03
            angle = 2 * math.degrees(math.acos(min(1.0, abs(float(q @ np.array(truth["q"]))))))
            assert angle < 1.0
            assert mode == "HOLD" and landed == "ON_GROUND"
            # garbage over UDP is counted in the sim's Health, and the sim keeps running
            health = bus.subscribe_latest(keys.health(service="sim"), expect="tagvio.Health/1")
            link.port.sendto(b"\x00garbage\xfd\x09", ("127.0.0.1", ob_local))
            deadline = time.monotonic() + 10.0
            counters: dict[str, int] = {}
            while time.monotonic() < deadline and counters.get("mavlink.bad_prefix", 0) < 1:
                h = health.recv(timeout=2.0)
                counters = h["counters"] if h else counters
            print("sim health counters:", counters)
            assert counters.get("mavlink.bad_prefix", 0) >= 1 and counters.get("mavlink.truncated", 0) >= 1
            assert sim.poll() is None
    finally:
        if telemetry is not None:
            telemetry.destroy()
        m.destroy()
        link.close()
    sim.send_signal(signal.SIGTERM)
    assert sim.wait(timeout=10) == 0


def test_bad_config_exits_2() -> None:
    """An unparsable address or an unknown key: exit code 2 with the key named, no traceback."""
    from services.sim.service import main

    assert main(["--no-bus", "--set", "mavlink_bind=nonsense"]) == 2
    assert main(["--no-bus", "--set", "no_such_key=1"]) == 2
