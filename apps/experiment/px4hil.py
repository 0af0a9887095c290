"""The ``px4-hil`` autopilot of lockstep experiments: real PX4 v1.17 SITL flying OUR simulated vehicle.

``tagvio experiment SCENARIO --autopilot px4-hil --out DIR`` flies the lockstep runner
(lockstep.py: camera rendered at sim time, the real detector and estimator, px4bridge,
offboard) with PX4 SITL in place of our autopilot, through PX4's simulator_mavlink interface
(the Gazebo-classic / jMAVSim contract; services/sim/hil.py has the message details):

- PX4 starts from ``PX4_SITL_DIR`` with airframe 10016 (``none_iris``: simulator_mavlink, no
  SIH) and configs/px4/<vehicle>-hil.params (our rotor geometry as CA_ROTOR*, gains for our
  vehicle, vision-only EKF2) plus ``--px4-set`` overrides; it connects as a TCP client to us
  on 127.0.0.1:4560;
- every 4 ms of sim time our physics (services/sim/dynamics.py, the vehicle file's mass,
  inertia, rotors) and IMU model (imu.py) produce one HIL_SENSOR stamped with the sim time,
  which IS PX4's clock (lockstep); the step ends when PX4 has answered with
  HIL_ACTUATOR_CONTROLS, whose motor outputs drive our rotors in the next step. PX4 never runs
  ahead of the sim and the sim never runs ahead of PX4: on a loaded machine the flight only
  takes longer in wall time;
- the rest is lockstep.py's flight: frames rendered from OUR exact truth at the sim time, the
  detector and estimator, the px4bridge core, whose MAVLink bytes go to PX4's onboard link over
  real UDP (127.0.0.1:14580 <-> 14540) and whose clock is the sim clock, so the ODOMETRY
  capture stamps are in PX4's clock after the timesync; after each datagram to PX4 the loop
  yields ``UDP_YIELD_S`` of wall time so PX4's MAVLink receiver sees it before the next step;
- ground truth is our own state (exact), PX4's own view comes from its ULog (px4ulog.py).

Before the trajectory starts, a warm-up (camera, vision and bridge running, no setpoints)
lets PX4 boot, align EKF2 on the vision and converge its own timesync (500 answers, TIMESYNC
raised to 100 Hz). Not deterministic to the bit (PX4's threads see the UDP datagrams when the
scheduler lets them), but independent of the machine's load to first order.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mav

from apps.experiment.lockstep import _Flight
from apps.experiment.px4sitl import PX4_TIMESYNC_CONVERGED, TIMESYNC_RATE_HZ, merged, parse_sets
from apps.px4sitl import ONBOARD_REMOTE_PORT, Px4Error, Px4Sitl
from services.sim.hil import HilVehicle, motor_commands
from services.sim.params import vehicle_params
from tagvio.px4params import Param, load_params
from tagvio.vehicle import load_vehicle

log = logging.getLogger("apps.experiment.px4hil")

REPO = Path(__file__).resolve().parents[2]
AIRFRAME_NONE_IRIS = 10016
SIM_PORT = 4560
ONBOARD_LOCAL_PORT = 14580
UDP_YIELD_S = 0.001
ACTUATOR_TIMEOUT_S = 30.0  # PX4 silent this long in lockstep: it is gone
WARMUP_MAX_S = 60.0  # sim seconds of warm-up before giving up
HIL_SYSID, HIL_COMPID = 1, 51


def default_params_file(vehicle: str) -> Path:
    """configs/px4/<vehicle>-hil.params (qr01 for a vehicle file path)."""
    name = vehicle if (REPO / "configs" / "px4" / f"{vehicle}-hil.params").exists() else "qr01"
    return REPO / "configs" / "px4" / f"{name}-hil.params"


class HilLink:
    """The simulator's end of simulator_mavlink: a TCP server PX4 connects to, HIL messages both ways."""

    def __init__(self, port: int = SIM_PORT) -> None:
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", port))
        self.server.listen(1)
        self.conn: socket.socket | None = None
        self.mav = mav.MAVLink(None, srcSystem=HIL_SYSID, srcComponent=HIL_COMPID)
        self.mav.robust_parsing = True
        self.actuators = 0  # HIL_ACTUATOR_CONTROLS received
        self.last: Any = None

    def accept(self, timeout: float, alive: Any) -> None:
        """Wait for PX4 to connect (``alive()`` raises if PX4 died meanwhile)."""
        self.server.settimeout(0.2)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                self.conn, _ = self.server.accept()
            except TimeoutError:
                alive()
                continue
            self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return
        raise Px4Error(f"PX4 did not connect to the simulator port {SIM_PORT} within {timeout} s")

    def send_sensor(self, fields: dict[str, Any]) -> None:
        """One HIL_SENSOR."""
        assert self.conn is not None
        self.conn.sendall(self.mav.hil_sensor_encode(**fields).pack(self.mav))

    def poll(self, wait_s: float) -> bool:
        """Read what PX4 sent, waiting up to ``wait_s`` for a HIL_ACTUATOR_CONTROLS; True if one came."""
        assert self.conn is not None
        before = self.actuators
        deadline = time.monotonic() + wait_s
        while True:
            remaining = deadline - time.monotonic()
            timeout = 0.0 if self.actuators > before or remaining <= 0 else remaining
            ready, _, _ = select.select([self.conn], [], [], timeout)
            if not ready:
                return self.actuators > before
            data = self.conn.recv(65536)
            if not data:
                raise Px4Error("PX4 closed the simulator connection")
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                    self.actuators += 1
                    self.last = m

    def close(self) -> None:
        """Close both sockets."""
        for s in (self.conn, self.server):
            if s is not None:
                s.close()


class UdpEndpoint:
    """PX4's onboard MAVLink link as lockstep.py's endpoint: datagrams to PX4, datagrams from PX4."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", ONBOARD_REMOTE_PORT))
        self.sock.setblocking(False)
        self.sent = 0

    def receive(self, datagram: bytes) -> None:
        """The bridge's datagram to PX4."""
        self.sock.sendto(datagram, ("127.0.0.1", ONBOARD_LOCAL_PORT))
        self.sent += 1

    def poll_outgoing(self) -> list[bytes]:
        """What PX4 sent since the last call."""
        out = []
        while True:
            try:
                out.append(self.sock.recv(65536))
            except (BlockingIOError, TimeoutError):
                return out

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class HilAutopilot:
    """Stands in for services.sim.autopilot.Autopilot in lockstep.py: our vehicle, PX4's brain.

    ``step(dt)`` sends one HIL_SENSOR per IMU period and waits for PX4's answer (lockstep);
    before PX4's first answer (it is booting) it paces the steps to the wall clock.
    """

    def __init__(self, vehicle: HilVehicle, link: HilLink, udp: UdpEndpoint, boot_unix_ns: int) -> None:
        self.vehicle = vehicle
        self.link = link
        self.udp = udp
        self._udp_seen = 0
        self.boot_unix_ns = boot_unix_ns
        self.motor_cmd = np.zeros(vehicle.body.n)
        self.armed = False

    def step(self, dt: float) -> None:
        """Advance ``dt`` (a whole number of IMU periods) with PX4 in the loop."""
        n = round(dt / self.vehicle.dt_imu)
        for _ in range(n):
            s = self.vehicle.step(self.motor_cmd)
            if self.udp.sent != self._udp_seen:  # let PX4's MAVLink receiver take it before time moves on
                self._udp_seen = self.udp.sent
                time.sleep(UDP_YIELD_S)
            self.link.send_sensor(self.vehicle.sensor_fields(s))
            if self.link.actuators == 0:
                self.link.poll(self.vehicle.dt_imu)  # booting: no lockstep yet, wall-paced
            elif not self.link.poll(ACTUATOR_TIMEOUT_S):
                raise Px4Error(f"PX4 sent no HIL_ACTUATOR_CONTROLS for {ACTUATOR_TIMEOUT_S} s")
            if self.link.last is not None:
                self.motor_cmd, self.armed = motor_commands(
                    self.link.last.controls, self.link.last.mode, self.vehicle.body.n
                )

    def truth(self) -> dict[str, Any]:
        """Our exact state, as Autopilot.truth()."""
        t = self.vehicle.t_sim_ns
        return {
            **self.vehicle.body.state.snapshot(),
            "armed": self.armed,
            "t_sim_ns": t,
            "stamp_ns": self.boot_unix_ns + t,
        }

    def status(self) -> dict[str, Any]:
        """What the progress log shows."""
        return {"mode": "armed" if self.armed else "disarmed"}


class HilFlight(_Flight):
    """lockstep.py's flight with PX4 SITL (simulator_mavlink) as the autopilot."""

    bridge_extra: ClassVar[dict[str, Any]] = {"offboard_require_timesync_answers": PX4_TIMESYNC_CONVERGED}

    def __init__(
        self,
        scn: Any,
        out: Path,
        *,
        record_images: bool,
        params_file: Path | None = None,
        sets: tuple[str, ...] = (),
    ) -> None:
        self.params_file = params_file
        self.sets = sets
        super().__init__(scn, out, record_images=record_images)

    def make_autopilot(self) -> tuple[Any, Any]:
        """PX4 started, connected to our simulator port, and the onboard UDP link."""
        vp = vehicle_params(load_vehicle(self.sim_cfg.vehicle))
        self.vehicle = HilVehicle(self.sim_cfg, vp)
        self.link = HilLink()
        self.udp = UdpEndpoint()
        self.sitl = Px4Sitl(self.px4_params(), airframe=AIRFRAME_NONE_IRIS, simulator="")
        self.sitl.start(wait=False)
        try:
            self.link.accept(60.0, self.sitl.ready)
        except BaseException:  # the flight never starts: close() will not run, so clean up here
            self.sitl.stop()
            self.sitl.cleanup()
            self.link.close()
            self.udp.close()
            raise
        return HilAutopilot(self.vehicle, self.link, self.udp, self.clock.now_ns()), self.udp

    def px4_params(self) -> list[Param]:
        """Our .params file + ``--px4-set`` overrides."""
        f = self.params_file or default_params_file(self.scn.vehicle)
        return merged(load_params(f), parse_sets(list(self.sets)))

    def _step(self, due: dict[str, int], periods: dict[str, int]) -> None:
        """One warm-up step: vision and bridge, no setpoints."""
        self._tick(self.clock.now_ns(), due, periods, setpoints=False)
        step = self.timing.step_ms / 1e3
        self.clock.advance(step)
        self.ap.step(step)
        self.bridge_in(self.ep.poll_outgoing())

    def before_fly(self) -> None:
        """Boot PX4 in lockstep, raise its TIMESYNC stream to 100 Hz, wait for 550 answers (~6 s sim).

        Camera, vision and bridge run meanwhile, so EKF2 is fusing when the trajectory starts;
        the bridge's offboard handshake then also waits for offboard_require_vision_s of vision.
        """
        periods = {"cam": round(1e9 / self.scn.rate_hz), "sp": 1, "truth": round(1e9 / 50.0)}
        now = self.clock.now_ns()
        due = {"cam": now + periods["cam"], "sp": now, "truth": now}
        t0 = now
        while not self.sitl.ready():
            self._step(due, periods)
        onboard = str(ONBOARD_LOCAL_PORT)
        self._shell_while_stepping(
            due, periods, "mavlink", "stream", "-r", str(TIMESYNC_RATE_HZ), "-s", "TIMESYNC", "-u", onboard
        )
        while self.bridge.stats.counter("timesync_answered") < PX4_TIMESYNC_CONVERGED + 50:
            if self.clock.now_ns() - t0 > WARMUP_MAX_S * 1e9:
                raise Px4Error(f"PX4 timesync did not converge within {WARMUP_MAX_S} s of sim time")
            self._step(due, periods)
        log.info(
            "px4-hil: PX4 up and its timesync converged at %.1f s sim time", (self.clock.now_ns() - t0) / 1e9
        )

    def _shell_while_stepping(self, due: dict[str, int], periods: dict[str, int], *args: str) -> None:
        """A PX4 shell command (its own thread) while the lockstep keeps PX4's clock going."""
        err: list[BaseException] = []

        def run() -> None:
            try:
                self.sitl.shell(*args)
            except Px4Error as e:
                err.append(e)

        th = threading.Thread(target=run, daemon=True)
        th.start()
        while th.is_alive():
            self._step(due, periods)
        if err:
            raise err[0]

    def close(self) -> None:
        """Stop PX4, keep its ULog and console in the output directory, close the sockets."""
        self.sitl.finish(self.out)
        self.link.close()
        self.udp.close()

    def add_metrics(self, data: Any, metrics: dict[str, Any], notes: list[str]) -> None:
        """PX4's own view from its ULog, the hover peak-to-peak."""
        from apps.experiment.px4ulog import hover_peak_to_peak, px4_view, px4_view_markdown

        out = self.out
        ulog = out / "px4.ulg"
        view = px4_view(ulog, None) if ulog.exists() else {}
        metrics["px4"] = {
            "hover_p2p_cm": hover_peak_to_peak(data),
            # the 8 s window above holds the tail of PX4's take-off (it climbs from ~3.5 s);
            # the last 4 s before the first leg are the settled hover
            "hover_p2p_last4s_cm": hover_peak_to_peak(data, 4.0),
            "mode": "hil",
            **view,
        }
        notes.append(px4_view_markdown(metrics["px4"]))
        notes.append(
            "PX4 SITL in the loop (simulator_mavlink, airframe 10016): our vehicle's physics and IMU "
            "as HIL_SENSOR, PX4's motor outputs back, lockstep on the sim time; truth is our own state."
        )


def hil_flight(params_file: Path | None = None, sets: tuple[str, ...] = ()) -> Callable[..., HilFlight]:
    """run_lockstep's ``flight_cls`` for a PX4-in-the-loop flight with these PX4 parameters."""

    def make(scn: Any, out: Path, *, record_images: bool) -> HilFlight:
        return HilFlight(scn, out, record_images=record_images, params_file=params_file, sets=sets)

    return make
