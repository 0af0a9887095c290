"""The simulator as a process: Truth on Zenoh, MAVLink over UDP, seen and flown by MAVSDK.

An independent MAVLink implementation (MAVSDK's C++ core, PyPI ``mavsdk``) must see a
PX4 autopilot, read its position and attitude, and fly it offboard. The vision loop is
closed through processes: Truth from the sim (Zenoh) -> this test -> ODOMETRY over UDP
(pymavlink, as a companion computer) -> the sim's EKF -> telemetry -> MAVSDK (GCS link).
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from conftest import free_udp_port
from pymavlink import mavutil

from tagvio import keys
from tagvio.bus import Bus
from tagvio.geometry import quat_angle


@dataclass
class LiveSim:
    """A running ``tagvio run sim`` with its ports, a companion link and a Zenoh session."""

    proc: Any
    onboard_local: int
    gcs_remote: int
    link: Any
    bus: Bus


class VisionFeeder:
    """Sends the sim's own Truth back as ODOMETRY (VISION, LOCAL_FRD) at ~30 Hz, in a thread."""

    def __init__(self, sim: LiveSim) -> None:
        self.sim = sim
        self.sub = sim.bus.subscribe_latest(keys.truth(), expect="tagvio.Truth/1")
        self.truth = self.sub.recv(timeout=30.0)
        assert self.truth is not None, "no Truth from the sim"
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> VisionFeeder:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)

    def latest(self) -> dict[str, Any]:
        """The newest Truth seen."""
        with self._lock:
            assert self.truth is not None
            return self.truth

    def _run(self) -> None:
        cov = [math.nan] * 21
        cov[0] = cov[6] = cov[11] = 1e-4
        while not self._stop.is_set():
            t = self.sub.recv(timeout=0.5)
            if t is None:
                continue
            with self._lock:
                self.truth = t
            self.sim.link.mav.odometry_send(
                t["stamp_ns"] // 1000, 20, 12, *t["p"], list(t["q"]),
                *[math.nan] * 6, cov, [math.nan] * 21, 0, 2, 100,
            )  # fmt: skip
            self._stop.wait(0.03)


@pytest.fixture
def live_sim(procs) -> Iterator[LiveSim]:
    """``tagvio run sim`` with an onboard link and a GCS link on free ports; SIGTERM -> exit 0."""
    ob_local, ob_remote, gcs_local, gcs_remote = (free_udp_port() for _ in range(4))
    proc = procs.start(
        "run", "sim",
        "--set", f"mavlink_bind=127.0.0.1:{ob_local}", "--set", f"mavlink_remote=127.0.0.1:{ob_remote}",
        "--set", f"gcs_bind=127.0.0.1:{gcs_local}", "--set", f"gcs_remote=127.0.0.1:{gcs_remote}",
    )  # fmt: skip
    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ob_remote}", source_system=1, source_component=197)
    try:
        with Bus("test-sim-live") as bus:
            hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=30.0)  # also selects MAVLink 2
            assert hb is not None and hb.autopilot == 12
            yield LiveSim(proc, ob_local, gcs_remote, link, bus)
    finally:
        link.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0


def _mavsdk(port: int):
    from mavsdk import ComponentType, Configuration, Mavsdk

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    assert m.add_any_connection(f"udpin://127.0.0.1:{port}").name == "SUCCESS"
    system = m.first_autopilot(15.0)
    assert system is not None, "MAVSDK found no autopilot"
    return m, system


@pytest.mark.slow
def test_mavsdk_sees_px4_and_reads_position_and_attitude(live_sim: LiveSim) -> None:
    """1. Close the vision loop (Truth -> ODOMETRY) for 4 s.
    2. MAVSDK (GROUND_STATION) on the GCS link: first_autopilot finds it, type PX4,
       flight mode HOLD, ON_GROUND; position and attitude telemetry arrive.
    3. MAVSDK's param plugin reads EKF2_EV_CTRL (15) and sets EKF2_EV_DELAY (50 ms).
    4. Send garbage over UDP to the onboard port.
    Result: MAVSDK's position equals truth within 3 cm, attitude within 1 deg; the garbage
    is counted in the sim's Health and the sim keeps running.
    """
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    m, system = _mavsdk(live_sim.gcs_remote)
    telemetry = Telemetry(system)
    try:
        assert system.autopilot_type().name == "PX4"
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
        with VisionFeeder(live_sim) as vo:
            time.sleep(4.0)
            truth = vo.latest()
        time.sleep(0.3)
        with lock:
            p, q = np.array(got["p"]), np.array(got["q"])
        telemetry.unsubscribe_position_velocity_ned(h_pos)
        telemetry.unsubscribe_attitude_quaternion(h_q)
        mode, landed = telemetry.flight_mode().name, telemetry.landed_state().name
        print(f"MAVSDK: position {p}, q {q}, mode {mode}, landed {landed}; truth {truth['p']}")
        assert np.linalg.norm(p - np.array(truth["p"])) < 0.03
        angle = math.degrees(quat_angle(q, truth["q"]))
        assert angle < 1.0
        assert mode == "HOLD" and landed == "ON_GROUND"

        # PX4 parameters through MAVSDK's param plugin (INT32 bytewise, as for PX4)
        from mavsdk.plugins.param.param import Param

        param = Param(system)
        try:
            assert param.get_param_int("EKF2_EV_CTRL") == 15
            assert param.get_param_float("EKF2_EV_DELAY") == pytest.approx(0.0)
            param.set_param_float("EKF2_EV_DELAY", 50.0)
            assert param.get_param_float("EKF2_EV_DELAY") == pytest.approx(50.0)
        finally:
            param.destroy()

        health = live_sim.bus.subscribe_latest(keys.health(service="sim"), expect="tagvio.Health/1")
        live_sim.link.port.sendto(b"\x00garbage\xfd\x09", ("127.0.0.1", live_sim.onboard_local))
        deadline = time.monotonic() + 10.0
        counters: dict[str, int] = {}
        while time.monotonic() < deadline and counters.get("mavlink.bad_prefix", 0) < 1:
            h = health.recv(timeout=2.0)
            counters = h["counters"] if h else counters
        assert counters.get("mavlink.bad_prefix", 0) >= 1 and counters.get("mavlink.truncated", 0) >= 1
        assert counters.get("ekf.ev_fused", 0) >= 10, counters  # the 4 s of vision above, fused
        assert live_sim.proc.poll() is None
    finally:
        telemetry.destroy()
        m.destroy()


@pytest.mark.slow
def test_mavsdk_flies_offboard_and_lands(live_sim: LiveSim) -> None:
    """1. Vision loop closed. 2. MAVSDK Offboard: position setpoint (N, E, D) = truth xy, -1 m;
    offboard.start() (its own setpoint stream + DO_SET_MODE), action.arm().
    3. Hover for a while, then offboard.stop() and action.land().
    Result: MAVSDK reports OFFBOARD and armed, the vehicle climbs to 1 m (truth within
    10 cm, EKF telemetry within 5 cm of truth), then lands and disarms itself.
    """
    from mavsdk.plugins.action.action import Action
    from mavsdk.plugins.offboard.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    m, system = _mavsdk(live_sim.gcs_remote)
    telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)
    try:
        with VisionFeeder(live_sim) as vo:
            time.sleep(2.0)  # EKF aligned on vision
            start = vo.latest()["p"]
            offboard.set_position_ned(PositionNedYaw(start[0], start[1], -1.0, 0.0))
            offboard.start()
            action.arm()
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and abs(vo.latest()["p"][2] + 1.0) > 0.05:
                time.sleep(0.2)
            time.sleep(2.0)
            mode, armed = telemetry.flight_mode().name, telemetry.armed()
            pv = telemetry.position_velocity_ned()
            est = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
            truth = np.array(vo.latest()["p"])
            print(f"MAVSDK offboard: mode {mode}, armed {armed}, EKF {est}, truth {truth}")
            assert mode == "OFFBOARD" and armed
            assert abs(truth[2] + 1.0) < 0.10 and np.linalg.norm(est - truth) < 0.05
            offboard.stop()
            action.land()
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and telemetry.armed():
                time.sleep(0.2)
            assert not telemetry.armed() and telemetry.landed_state().name == "ON_GROUND"
    finally:
        for plugin in (telemetry, action, offboard):
            plugin.destroy()
        m.destroy()


def test_bad_config_exits_2() -> None:
    """An unparsable address or an unknown key: exit code 2 with the key named, no traceback."""
    from services.sim.service import main

    assert main(["--no-bus", "--set", "mavlink_bind=nonsense"]) == 2
    assert main(["--no-bus", "--set", "no_such_key=1"]) == 2
