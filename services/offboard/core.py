"""The offboard core: trajectory samples -> Setpoint messages, driven by a Clock.

Pure: no Zenoh, no MAVLink. ``tick()`` returns the Setpoint of the current time; the service
calls it at ``rate_hz``, the lockstep runner at each simulated tick. Arming is a request
(``Setpoint.arm``) that px4bridge turns into COMMAND_LONG arm + DO_SET_MODE offboard when its
own switch is on; once the trajectory is over the phase is ``done`` and ``arm`` is false
(px4bridge may then disarm the landed vehicle).
"""

from __future__ import annotations

from typing import Any

from tagvio.clock import Clock
from tagvio.trajectory import Sample, Trajectory
from tagvio.wire import header

SCHEMA = "tagvio.Setpoint/1"


def setpoint_message(sample: Sample, *, stamp_ns: int, seq: int, source: str, arm: bool) -> dict[str, Any]:
    """A ``tagvio.Setpoint/1`` of one trajectory sample."""
    return {
        **header(SCHEMA, stamp_ns=stamp_ns, seq=seq, source=source),
        "p": [float(x) for x in sample.p],
        "v": [float(x) for x in sample.v],
        "a": [float(x) for x in sample.a],
        "yaw": float(sample.yaw),
        "yaw_rate": float(sample.yaw_rate),
        "phase": sample.phase,
        "arm": bool(arm),
    }


class OffboardCore:
    """Setpoints of one trajectory against a clock; the trajectory starts at ``start()``."""

    def __init__(
        self,
        trajectory: Trajectory,
        clock: Clock,
        *,
        source: str = "offboard",
        arm: bool = False,
        arm_at_s: float = 1.0,
    ) -> None:
        self.trajectory = trajectory
        self.clock = clock
        self.source = source
        self.arm = arm
        self.arm_at_s = arm_at_s
        self._t0: float | None = None
        self.seq = 0
        self.last: Sample | None = None

    def start(self) -> None:
        """Start the trajectory clock now (called implicitly by the first tick)."""
        self._t0 = self.clock.monotonic()

    @property
    def started(self) -> bool:
        """True once the trajectory clock runs."""
        return self._t0 is not None

    def elapsed(self) -> float:
        """Seconds since start()."""
        if self._t0 is None:
            return 0.0
        return self.clock.monotonic() - self._t0

    @property
    def done(self) -> bool:
        """True once the trajectory (landing included) is over."""
        return self.last is not None and self.last.phase == "done"

    def tick(self) -> dict[str, Any]:
        """The Setpoint for the current time."""
        if self._t0 is None:
            self.start()
        t = self.elapsed()
        s = self.trajectory.sample(t)
        self.last = s
        self.seq += 1
        arm = self.arm and t >= self.arm_at_s and s.phase != "done"
        return setpoint_message(s, stamp_ns=self.clock.now_ns(), seq=self.seq, source=self.source, arm=arm)
