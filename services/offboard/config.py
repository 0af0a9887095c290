"""Configuration of the offboard service."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Config:
    """Offboard service settings (``--config FILE``, ``TAGVIO_OFFBOARD_<FIELD>``, ``--set k=v``).

    Attributes:
        trajectory: seed trajectoryParameters.yaml to fly.
        rate_hz: Setpoint publishing rate (PX4 needs >= 2 Hz in offboard; the seed used 10).
        arm: request arming and the switch to offboard (``Setpoint.arm``); px4bridge acts on it
            only when its own offboard switch is enabled too.
        arm_at_s: when the arm request starts (the seed armed at tick 10 = 1 s).
        start_delay_s: wait this long after start-up before the trajectory clock starts.
        exit_when_done: stop the service after publishing ``done`` for ``done_hold_s``.
        done_hold_s: how long ``done`` setpoints keep going out before exiting.
    """

    trajectory: str = "configs/trajectories/square.yaml"
    rate_hz: float = 20.0
    arm: bool = False
    arm_at_s: float = 1.0
    start_delay_s: float = 0.0
    exit_when_done: bool = False
    done_hold_s: float = 2.0

    def __post_init__(self) -> None:
        if not 2.0 <= self.rate_hz <= 200.0:
            raise ValueError(f"rate_hz must be in [2, 200], got {self.rate_hz}")
