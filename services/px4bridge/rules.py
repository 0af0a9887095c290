"""What px4bridge decides whatever the wire: pose admission, timesync trust, setpoints, offboard.

Both transports (core.py: MAVLink; zenohcore.py: PX4's native Zenoh/uORB) subclass
:class:`BridgeRules`, so a VisionPose is admitted or dropped by the same rules with the same
counters (``vo_dropped.<reason>``), a pose is held while the clock mapping is not trusted for the
same ``timesync_wait_s``, a clock step restarts the mapping the same way, a Setpoint is
validated the same way, and the offboard handshake (offboard.py) is stepped with the same
conditions (streaming, vision flowing, the autopilot's own timesync answered). A transport adds
only its bytes: how a pose, a setpoint and a command are encoded and how the autopilot's
messages are read.

A subclass sets ``link_up`` and ``linked`` (an autopilot bound and its link up), feeds
``timesync`` with round trips through :meth:`_timesync_sample` and implements
:meth:`_autopilot_view` (armed, main mode) for the handshake.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from services.px4bridge.config import Config
from services.px4bridge.convert import PoseRejectedError, check_vision_pose
from services.px4bridge.offboard import AutopilotView, Command, OffboardHandshake
from services.px4bridge.timesync import TimesyncEstimator
from tagvio.clock import Clock
from tagvio.health import HealthStats

log = logging.getLogger("tagvio.px4bridge")


@dataclass(frozen=True)
class AdmittedPose:
    """A VisionPose that passed every rule: checked p, q, cov, its capture stamp and our time."""

    p: list[float]
    q: list[float]
    cov: Any
    stamp_ns: int
    now_ns: int


class BridgeRules:
    """The transport-independent state and rules of the bridge (module docstring)."""

    def __init__(
        self,
        config: Config,
        clock: Clock,
        *,
        stats: HealthStats | None = None,
        source: str = "px4bridge",
    ) -> None:
        self.config = config
        self.clock = clock
        self.stats = stats or HealthStats("px4bridge", source)
        self.source = source
        self.link_up = False
        self.autopilot: tuple[int, int] | None = None  # (system id, component id) once bound
        self.timesync = TimesyncEstimator(
            window=config.timesync_window,
            min_samples=config.timesync_min_samples,
            max_rtt_ns=round(config.timesync_max_rtt_s * 1e9),
            jump_ns=round(config.timesync_jump_s * 1e9),
            tolerance_ns=round(config.timesync_tolerance_s * 1e9),
        )
        self._last_vo_stamp = 0
        self._vo_last_at = -math.inf
        self._vo_streak_since = math.inf
        self._setpoint: dict[str, Any] | None = None
        self._setpoint_at = -math.inf
        self._offboard = OffboardHandshake(config, self.stats)
        self._answered_on_link = 0
        self._answered: set[tuple[int, int]] = set()  # autopilots whose TIMESYNC we ever answered
        self._logged: set[str] = set()
        self._was_converged = False
        self._untrusted_since: float | None = None  # monotonic s; None while timesync is trusted
        self._wall_minus_mono: int | None = None
        self._setup()

    def _setup(self) -> None:
        """The transport's own state (called at the end of __init__)."""

    # -- small helpers ----------------------------------------------------------------

    @property
    def linked(self) -> bool:
        """An autopilot is bound and its link is up (the transport says how it knows)."""
        return self.autopilot is not None and self.link_up

    def status(self) -> dict[str, Any]:
        """A summary for Health's message and tests."""
        ts = self.timesync
        return {
            "link_up": self.link_up,
            "autopilot": self.autopilot,
            "timesync_converged": ts.converged,
            "timesync_offset_ms": None if ts.offset_ns is None else ts.offset_ns / 1e6,
            "timesync_rtt_ms": None if ts.best_rtt_ns is None else ts.best_rtt_ns / 1e6,
            "timesync_samples": ts.n_samples,
            "offboard": self._offboard.state,
            "offboard_reason": self._offboard.reason,
        }

    def _once(self, kind: str, text: str, *args: object) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning(text + " (logged once; counted in Health)", *args)

    def _gauge(self, name: str, value: int) -> None:
        self.stats.count(name, int(value) - self.stats.counter(name))

    @property
    def offboard_state(self) -> str:
        """The handshake state: idle, streaming, mode, arm, active, land_pending, landing, refused."""
        return self._offboard.state

    def to_autopilot_ns(self, unix_ns: int) -> int | None:
        """A local (UNIX) time in the autopilot's clock, None before timesync converged."""
        return self.timesync.to_remote(unix_ns) if self.timesync.converged else None

    @property
    def timesync_trusted(self) -> bool:
        """Converged and no clock jump suspected: stamps mapped into the autopilot clock are right."""
        return self.timesync.converged and not self.timesync.jump_suspected

    def _timesync_period(self) -> float:
        """Seconds between TIMESYNC probes: timesync_hz once trusted, timesync_burst_hz before."""
        return 1.0 / (self.config.timesync_hz if self.timesync_trusted else self.config.timesync_burst_hz)

    # -- time ----------------------------------------------------------------------------

    def _check_wall_clock(self) -> None:
        """Restart timesync when our wall clock stepped (wall - monotonic moved by > jump_ns)."""
        m0 = self.clock.monotonic()
        wall = self.clock.now_ns()
        m1 = self.clock.monotonic()
        if m1 - m0 > 0.001:  # preempted between the reads: this pair says nothing
            return
        diff = wall - round((m0 + m1) / 2 * 1e9)
        prev, self._wall_minus_mono = self._wall_minus_mono, diff
        if prev is None or abs(diff - prev) <= self.timesync.jump_ns:
            return
        self.stats.count("clock_step")
        log.warning("px4bridge: our wall clock stepped by %.3f s: timesync restarts", (diff - prev) / 1e9)
        self.timesync.reset()
        self._forget_probes()  # their send times are in the old clock: their answers would mislead
        self._last_vo_stamp = 0  # as for a jump found by timesync (see _timesync_sample)
        self._was_converged = False
        self._gauge("timesync_converged", 0)
        self._untrusted_since = m1

    def _forget_probes(self) -> None:
        """Drop the round trips in flight (the transport keeps them)."""

    def _hold_reason(self, mono: float) -> str | None:
        """Why a pose must wait for timesync now (time_domain autopilot), None to send it."""
        if self.config.time_domain != "autopilot" or self._untrusted_since is None:
            return None
        reason = "jump_suspected" if self.timesync.jump_suspected else "unsynced"
        if self.autopilot in self._answered:
            return reason  # it holds our presented clock: a UNIX stamp would be 1.7e9 s off
        if mono - self._untrusted_since >= self.config.timesync_wait_s:
            return None  # waited long enough: send UNIX-stamped (the autopilot stamps by arrival)
        return reason

    def _timesync_sample(self, ts1: int, tc1: int, t3: int) -> None:
        """One round trip (our send, the autopilot's clock, our receipt; ns) into the estimator."""
        resets = self.timesync.resets
        trusted = self.timesync_trusted
        if self.timesync.add(ts1, tc1, t3):
            self.stats.count("timesync_samples")
            if self.timesync.best_rtt_ns is not None:
                self.stats.observe_ms("timesync_rtt", (t3 - ts1) / 1e6)
        else:
            self.stats.count("timesync_rejected")
        if self.timesync.resets != resets:
            # a clock stepped (NTP on our side, a reboot on the autopilot's): capture stamps from
            # before the step say nothing about the order of those after it, so the duplicate
            # check restarts (else a backward step drops every pose for the length of the step)
            self.stats.count("timesync_jump")
            self._last_vo_stamp = 0
        if self.timesync.converged and not self._was_converged:
            log.info(
                "px4bridge: timesync converged, offset %.3f ms, best rtt %.3f ms",
                (self.timesync.offset_ns or 0) / 1e6,
                (self.timesync.best_rtt_ns or 0) / 1e6,
            )
        self._was_converged = self.timesync.converged
        self._gauge("timesync_converged", int(self.timesync.converged))
        if self.timesync_trusted:
            self._untrusted_since = None
        elif trusted:  # the first suspicious sample: the wait for a verdict starts now
            self._untrusted_since = self.clock.monotonic()

    def _link_came_up(self) -> None:
        """A (re)connected autopilot: the wait for a trusted timesync starts now."""
        if not self.timesync_trusted:
            self._untrusted_since = self.clock.monotonic()

    def _reset_link_state(self) -> None:
        """Link down: forget the timesync and the handshake (a new link starts from scratch)."""
        self.link_up = False
        self.timesync.reset()
        self._forget_probes()
        self._was_converged = False
        self._gauge("timesync_converged", 0)
        self._offboard.reset()
        self._answered_on_link = 0

    # -- vision --------------------------------------------------------------------------

    def _admit_pose(self, msg: dict[str, Any]) -> AdmittedPose | None:
        """The rules every VisionPose passes before any transport sends it (README "On failure")."""
        self.stats.tick("vo_in")
        self._check_wall_clock()
        try:
            p, q, cov = check_vision_pose(msg)
            stamp = int(msg["stamp_ns"])
            now = self.clock.now_ns()
            age = (now - stamp) / 1e9
            if age > self.config.max_age_s:
                raise PoseRejectedError(
                    "stale", f"{age * 1e3:.0f} ms old (max_age_s {self.config.max_age_s})"
                )
            if -age > self.config.max_future_s:
                raise PoseRejectedError("future", f"stamped {-age * 1e3:.0f} ms in the future")
            if stamp <= self._last_vo_stamp:
                raise PoseRejectedError("duplicate", "not newer than the last forwarded pose")
            if not self.linked:
                raise PoseRejectedError("no_autopilot", "no autopilot link")
            hold = self._hold_reason(self.clock.monotonic())
            if hold is not None:
                raise PoseRejectedError(
                    hold,
                    "timesync not trusted yet (held until it is; an autopilot that never synchronised"
                    f" with us gets UNIX stamps after {self.config.timesync_wait_s} s)",
                )
        except PoseRejectedError as rej:
            self.stats.count("vo_dropped")
            self.stats.count(f"vo_dropped.{rej.reason}")
            self._once(f"vo.{rej.reason}", "px4bridge: VisionPose dropped, %s", rej)
            return None
        self._last_vo_stamp = stamp
        mono = self.clock.monotonic()
        if mono - self._vo_last_at > 0.5:
            self._vo_streak_since = mono
        self._vo_last_at = mono
        return AdmittedPose(p, q, cov, stamp, now)

    def _sample_time_us(self, stamp_ns: int) -> int:
        """The capture stamp as the autopilot should see it (time_domain; UNIX us while unsynced)."""
        mapped = self.to_autopilot_ns(stamp_ns) if self.config.time_domain == "autopilot" else None
        if self.config.time_domain == "autopilot" and mapped is None:
            self.stats.count("vo_sent_unsynced")
        return max(1, (mapped if mapped is not None else stamp_ns) // 1000)

    def _pose_sent(self, pose: AdmittedPose) -> None:
        """Count one pose handed to the transport."""
        self.stats.count("vo_forwarded")
        self.stats.tick("odometry_out")
        self.stats.observe_ms("e2e", (pose.now_ns - pose.stamp_ns) / 1e6)

    # -- setpoints and the offboard handshake ------------------------------------------

    def _accept_setpoint(self, msg: dict[str, Any]) -> bool:
        """Validate and store a Setpoint (counted, logged once when malformed)."""
        self.stats.tick("setpoint_in")
        if not self.config.forward_setpoints:
            return False
        try:
            vals = [*msg["p"], *msg["v"], *msg["a"], msg["yaw"], msg["yaw_rate"]]
            ok = len(vals) == 11 and all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in vals
            )
        except (KeyError, TypeError):
            ok = False
        if not ok:
            self.stats.count("setpoint_dropped.malformed")
            self._once("setpoint.malformed", "px4bridge: malformed Setpoint dropped")
            return False
        self._setpoint = msg
        self._setpoint_at = self.clock.monotonic()
        return True

    def _streaming(self) -> bool:
        fresh = self.clock.monotonic() - self._setpoint_at <= self.config.setpoint_timeout_s
        return (
            self.config.forward_setpoints
            and self._setpoint is not None
            and fresh
            and self._offboard.state != "landing"
        )

    def _vision_ready(self, now: float) -> bool:
        """Vision has flowed for offboard_require_vision_s and the autopilot's timesync had its answers."""
        if self._answered_on_link < self.config.offboard_require_timesync_answers:
            return False
        need = self.config.offboard_require_vision_s
        if need <= 0:
            return True
        return now - self._vo_last_at <= 0.5 and now - self._vo_streak_since >= need

    def _autopilot_view(self) -> AutopilotView:
        raise NotImplementedError

    def _offboard_commands(self, now: float) -> list[Command]:
        """Advance the handshake (offboard.py); only ever acts with Config.offboard and Setpoint.arm."""
        sp = self._setpoint
        if not self.config.offboard or sp is None or not self.linked:
            return []
        return self._offboard.step(
            now, sp, self._autopilot_view(), streaming=self._streaming(), vision_ready=self._vision_ready(now)
        )
