"""The offboard handshake: stream setpoints, switch PX4 to OFFBOARD, arm, land; never disarm.

Pure state machine (no bytes, no clock): :class:`OffboardHandshake` is stepped by the core
with the time, the newest Setpoint and what it knows of the autopilot, and returns the
COMMAND_LONGs to send (:class:`Command`); COMMAND_ACKs come back through :meth:`on_ack`.

States: ``idle -> streaming -> mode -> arm -> active (-> land_pending -> landing)``, or
``refused``. Only with ``Config.offboard`` true AND ``Setpoint.arm`` true:

- ``streaming``: wait for ``offboard_warmup`` setpoints streamed (:meth:`streamed_one`) and
  ``offboard_require_vision_s`` of vision (the core's ``vision_ready``);
- ``mode``: MAV_CMD_DO_SET_MODE (param1 MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 6 = PX4
  main mode OFFBOARD), skipped when PX4 already is in OFFBOARD;
- ``arm``: MAV_CMD_COMPONENT_ARM_DISARM(1) until the HEARTBEAT says armed -> ``active``;
- ``Setpoint.phase == "land"``: one MAV_CMD_NAV_LAND -> ``land_pending`` -> ``landing``.

A command without ACK is resent after ``command_timeout_s`` (confirmation + 1) up to
``command_retries`` times, then ``refused``; DENIED / FAILED / UNSUPPORTED refuse at once,
IN_PROGRESS restarts the timeout, TEMPORARILY_REJECTED is resent. ``refused`` waits for
``Setpoint.arm`` to go false; a landed, disarmed vehicle with ``arm`` false returns to idle.
A pilot's mode switch is never overridden: the handshake runs once per arm request.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from services.px4bridge.config import Config
from tagvio.health import HealthStats

log = logging.getLogger("tagvio.px4bridge")

PX4_MAIN_MODE_OFFBOARD = 6
_TERMINAL_REFUSALS = (
    mavlink.MAV_RESULT_DENIED,
    mavlink.MAV_RESULT_UNSUPPORTED,
    mavlink.MAV_RESULT_FAILED,
)
_NEXT_ON_ACCEPT = {
    mavlink.MAV_CMD_DO_SET_MODE: "arm",
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "active",
    mavlink.MAV_CMD_NAV_LAND: "landing",
}


@dataclass(frozen=True)
class Command:
    """A COMMAND_LONG to send: command id, params (up to 7) and confirmation."""

    command: int
    params: tuple[float, ...]
    confirmation: int = 0


@dataclass
class PendingCommand:
    """A COMMAND_LONG waiting for its COMMAND_ACK."""

    command: int
    params: tuple[float, ...]
    sent_at: float
    attempts: int = 1


@dataclass(frozen=True)
class AutopilotView:
    """What the handshake needs to know of the autopilot (from its HEARTBEAT)."""

    armed: bool
    px4_main_mode: int


@dataclass
class OffboardHandshake:
    """The handshake's state (module docstring); ``history`` lists the states passed through."""

    config: Config
    stats: HealthStats
    state: str = "idle"
    streamed: int = 0
    pending: PendingCommand | None = None
    land_sent: bool = False
    reason: str = ""
    history: list[str] = field(default_factory=list)

    def reset(self) -> None:
        """Back to idle (link lost, landed): a later arm request starts over."""
        self.state, self.streamed, self.pending, self.land_sent, self.reason = "idle", 0, None, False, ""
        self.history = []

    def streamed_one(self) -> None:
        """Count one setpoint streamed to the autopilot (the warm-up)."""
        self.streamed += 1

    def _set(self, state: str, reason: str = "") -> None:
        if self.state != state:
            self.history.append(state)
            log.info("px4bridge: offboard %s -> %s %s", self.state, state, reason)
        self.state, self.reason = state, reason
        if state == "refused":
            self.stats.count("offboard_refused")
            log.warning("px4bridge: offboard handshake stopped: %s", reason)

    def _send(self, now: float, command: int, params: tuple[float, ...]) -> Command:
        self.pending = PendingCommand(command, params, now)
        return Command(command, params)

    def _resend(self, now: float) -> list[Command]:
        pend = self.pending
        if pend is None or now - pend.sent_at <= self.config.command_timeout_s:
            return []
        if pend.attempts >= self.config.command_retries:
            self.pending = None
            self._set("refused", f"command {pend.command}: no ACK after {pend.attempts} tries")
            return []
        pend.attempts += 1
        pend.sent_at = now
        return [Command(pend.command, pend.params, pend.attempts - 1)]

    def step(
        self,
        now: float,
        setpoint: dict[str, Any],
        ap: AutopilotView,
        *,
        streaming: bool,
        vision_ready: bool,
    ) -> list[Command]:
        """Advance the handshake; the commands to send now."""
        out = self._resend(now)
        wants_arm = setpoint.get("arm") is True
        if setpoint.get("phase") == "land" and self.state in ("active", "arm", "mode", "streaming"):
            if ap.armed and not self.land_sent:
                self.land_sent = True
                self._set("land_pending")
                out.append(
                    self._send(
                        now, mavlink.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)
                    )
                )
            return out
        if self.state == "idle" and wants_arm and streaming:
            self.streamed = 0
            self._set("streaming")
        elif self.state == "streaming":
            if not wants_arm:
                self._set("idle")
            elif self.streamed >= self.config.offboard_warmup and vision_ready:
                if ap.px4_main_mode == PX4_MAIN_MODE_OFFBOARD:
                    self._set("arm")
                else:
                    self._set("mode")
                    mode = (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_MODE_OFFBOARD))
                    out.append(self._send(now, mavlink.MAV_CMD_DO_SET_MODE, mode))
        elif self.state == "mode" and not wants_arm and self.pending is None:
            self._set("idle")
        if self.state == "arm" and self.pending is None:
            if ap.armed:
                self._set("active")
            elif wants_arm:
                out.append(self._send(now, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)))
            else:
                self._set("idle")
        if self.state == "refused" and not wants_arm:
            self.reset()  # the user toggles arm to try again
        elif self.state in ("active", "land_pending", "landing") and not wants_arm and not ap.armed:
            self.reset()  # landed and disarmed: a later arm request starts over
        return out

    def on_ack(self, command: int, result: int, now: float) -> bool:
        """A COMMAND_ACK for us; False (counted by the caller) when no such command is pending."""
        pend = self.pending
        if pend is None or command != pend.command:
            return False
        self.stats.count(f"command_ack.{pend.command}.{result}")
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.pending = None
            if pend.command in _NEXT_ON_ACCEPT:
                self._set(_NEXT_ON_ACCEPT[pend.command])
        elif result == mavlink.MAV_RESULT_IN_PROGRESS:
            pend.sent_at = now
        elif result in _TERMINAL_REFUSALS:
            self.pending = None
            self._set("refused", f"command {pend.command} refused (MAV_RESULT {result})")
        # TEMPORARILY_REJECTED: the timeout resends it
        return True
