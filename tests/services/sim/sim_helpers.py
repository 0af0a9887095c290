"""A companion-computer peer for the simulator tests: speaks MAVLink bytes to the sim core.

It stands where px4bridge stands, written independently of it with plain pymavlink:
ODOMETRY from truth plus Gaussian noise (the thesis' VO model, eq. 3), stamped in its own
clock (UNIX time, like the bridge), optional answers to the autopilot's TIMESYNC
requests, offboard setpoints and COMMAND_LONGs. ``fly`` runs the closed loop in lockstep.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from services.sim.autopilot import Autopilot
from services.sim.config import Config
from services.sim.mavlink_endpoint import MavlinkEndpoint
from tagvio.clock import SimClock

DT = 0.004


@dataclass
class Companion:
    """The peer: its own MAVLink encoder (sysid 1, compid 197 = visual-inertial odometry)."""

    clock: SimClock
    sysid: int = 1
    compid: int = 197
    vo_sigma: float = 0.01
    answer_timesync: bool = True
    seed: int = 7
    received: list[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.mav = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.rng = np.random.default_rng(self.seed)
        self.outbox: list[bytes] = []

    def pack(self, msg: Any) -> bytes:
        """Encode one message (and advance the sequence number)."""
        b = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return b

    def send(self, msg: Any) -> None:
        """Queue one message for the autopilot."""
        self.outbox.append(self.pack(msg))

    def odometry(
        self,
        p: np.ndarray,
        q: np.ndarray,
        *,
        time_usec: int | None = None,
        frame: int = mav.MAV_FRAME_LOCAL_FRD,
        estimator: int = mav.MAV_ESTIMATOR_TYPE_VISION,
        quality: int = 100,
        reset_counter: int = 0,
        var: float | None = None,
    ) -> Any:
        """An ODOMETRY message (covariance diagonal = var, default vo_sigma^2)."""
        v = self.vo_sigma**2 if var is None else var
        cov = [math.nan] * 21
        cov[0] = cov[6] = cov[11] = v
        cov[15] = cov[18] = cov[20] = 0.03**2
        t = self.clock.now_ns() // 1000 if time_usec is None else time_usec
        nan = math.nan
        return self.mav.odometry_encode(
            t, frame, mav.MAV_FRAME_BODY_FRD, *[float(x) for x in p], [float(x) for x in q],
            nan, nan, nan, nan, nan, nan, cov, [nan] * 21, reset_counter, estimator, quality,
        )  # fmt: skip

    def vo_from_truth(self, ap: Autopilot, **kw: Any) -> Any:
        """ODOMETRY of the true pose plus noise (eq. 3 without bias)."""
        tr = ap.truth()
        return self.odometry(tr["p"] + self.rng.normal(0.0, self.vo_sigma, 3), tr["q"], **kw)

    def position_setpoint(self, x: float, y: float, z: float, yaw: float = 0.0) -> Any:
        """SET_POSITION_TARGET_LOCAL_NED with position and yaw only."""
        mask = 0b100111111000  # ignore velocity, acceleration, yaw rate
        return self.mav.set_position_target_local_ned_encode(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, mask, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0
        )

    def command(self, cmd: int, *params: float, target: tuple[int, int] = (1, 1)) -> Any:
        """COMMAND_LONG with up to 7 parameters."""
        p = [*params, *[0.0] * (7 - len(params))]
        return self.mav.command_long_encode(target[0], target[1], cmd, 0, *p)

    def take(self, datagrams: list[bytes]) -> list[Any]:
        """Decode the autopilot's output; answer TIMESYNC requests in our clock."""
        out = []
        for d in datagrams:
            for m in self.parser.parse_buffer(d) or []:
                out.append(m)
                if m.get_type() == "TIMESYNC" and m.tc1 == 0 and self.answer_timesync:
                    self.send(self.mav.timesync_encode(self.clock.now_ns(), m.ts1))
        self.received.extend(out)
        return out


def make_sim(**cfg: Any) -> tuple[SimClock, Autopilot, MavlinkEndpoint]:
    """A lockstep simulator: clock, autopilot and its MAVLink endpoint."""
    clock = SimClock()
    ap = Autopilot(Config(**cfg), clock=clock)
    return clock, ap, MavlinkEndpoint(ap)


def fly(
    clock: SimClock,
    ap: Autopilot,
    ep: MavlinkEndpoint,
    peer: Companion,
    duration_s: float,
    *,
    vo_every: int = 8,
    vo_on: Callable[[float], bool] = lambda t: True,
    setpoint: tuple[float, float, float] | None = None,
    sp_on: Callable[[float], bool] = lambda t: True,
    each: Callable[[float], None] | None = None,
) -> None:
    """Run the loop for duration_s of simulated time (4 ms steps, VO at 250/vo_every Hz)."""
    n = round(duration_s / DT)
    for k in range(n):
        t = ap.time_s()
        if k % vo_every == 0 and vo_on(t):
            peer.send(peer.vo_from_truth(ap))
        if setpoint is not None and k % 10 == 0 and sp_on(t):
            peer.send(peer.position_setpoint(*setpoint))
        if each is not None:
            each(t)
        for b in peer.outbox:
            ep.receive(b)
        peer.outbox.clear()
        clock.advance(DT)
        ap.step(DT)
        peer.take(ep.poll_outgoing())


def acks(peer: Companion, command: int) -> list[int]:
    """Results of every COMMAND_ACK the peer got for ``command``."""
    return [m.result for m in peer.received if m.get_type() == "COMMAND_ACK" and m.command == command]
