"""The simulated vehicle and its PX4-like autopilot, as one steppable core (no I/O).

Lockstep use (one process, simulated clock; see mavlink_endpoint.py for the bytes side)::

    ap = Autopilot(Config(), clock=SimClock())      # vehicle from Config.vehicle
    ap.step(0.004)                                  # advance physics/IMU/EKF/control by dt
    ap.truth()       # dict: p, q, v, w (map frame W, z down; body FRD), armed, t_sim_ns, stamp_ns
    ap.ekf_state()   # dict: p, v, q, biases, variances, aided, pos_valid (the autopilot's estimate)
    ap.history_arrays()  # with Config.record_hz > 0: t_s, truth_p/v, ekf_p/v, pos_valid, armed, mode
    ap.time_us()     # the autopilot's clock: microseconds since boot (PX4 hrt_absolute_time)

The clock passed in is read once, at construction, for the UNIX time of boot; after that
the autopilot's time is its own simulated time (``step`` advances it), so truth stamps are
``boot_unix_ns + t_sim_ns``: in lockstep, advance the shared SimClock by the same dt you
step. The controller flies on the EKF estimate, never on truth (truth only reaches the
land detector, standing in for PX4's thrust/vertical-speed land detector).

Commander (a small PX4 commander/navigator): nav states HOLD (AUTO_LOITER), POSCTL,
OFFBOARD, TAKEOFF, LAND, DESCEND; arming checks; failsafes:
- offboard loss: in OFFBOARD with no setpoint for COM_OF_LOSS_T -> COM_OBL_ACT (land or
  hold), or DESCEND when the position is not valid;
- position loss (EKF position invalid for COM_POS_FS_DELAY, i.e. vision gone for longer
  than EKF2_NOAID_TOUT) in a mode that needs position -> DESCEND (level, reduced hover
  thrust, open loop in altitude, as PX4's descend without a height estimate);
- automatic disarm after landing (COM_DISARM_LAND) or when never taking off (COM_DISARM_PRFLT).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from services.sim.config import Config
from services.sim.control import AttitudeController, Mixer, PositionController, RateController, Setpoint
from services.sim.dynamics import Multirotor
from services.sim.ekf import Ekf, VisionSample
from services.sim.imu import Imu, ImuSample
from services.sim.params import VehicleParams, vehicle_params
from services.sim.quat import F64, q_from_yaw, yaw_of
from tagvio import wire
from tagvio.clock import Clock, WallClock
from tagvio.geometry import quat_canonical, quat_exp, quat_multiply, unit_quat_to_rot
from tagvio.vehicle import load_vehicle


class NavState(Enum):
    """Navigation states of the commander."""

    POSCTL = "POSCTL"
    HOLD = "HOLD"
    TAKEOFF = "TAKEOFF"
    LAND = "LAND"
    DESCEND = "DESCEND"
    OFFBOARD = "OFFBOARD"

    @property
    def px4_mode(self) -> tuple[int, int]:
        """PX4 (main_mode, sub_mode); PX4 reports DESCEND as AUTO/LAND."""
        return _PX4_MODES[self.value]

    @property
    def custom_mode(self) -> int:
        """PX4 HEARTBEAT custom_mode: main mode in byte 2, sub mode in byte 3."""
        main, sub = self.px4_mode
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> NavState | None:
        """The state a DO_SET_MODE (main, sub) asks for, None if not simulated."""
        for name, (m, s) in _PX4_MODES.items():
            if name != "DESCEND" and m == main and (m != 4 or s == sub):
                return cls(name)
        return None


# PX4 px4_custom_mode.h: MAIN 1 MANUAL, 2 ALTCTL, 3 POSCTL, 4 AUTO, 5 ACRO, 6 OFFBOARD,
# 7 STABILIZED; AUTO sub 1 READY, 2 TAKEOFF, 3 LOITER, 4 MISSION, 5 RTL, 6 LAND.
_PX4_MODES = {
    "POSCTL": (3, 0),
    "HOLD": (4, 3),
    "TAKEOFF": (4, 2),
    "LAND": (4, 6),
    "DESCEND": (4, 6),
    "OFFBOARD": (6, 0),
}

MODES_NEEDING_POSITION = {"POSCTL", "HOLD", "TAKEOFF", "LAND", "OFFBOARD"}


@dataclass
class CommandResult:
    """Outcome of a command: MAV_RESULT value and a reason for the log."""

    result: int
    reason: str = ""


MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3


@dataclass
class Events:
    """Log of commander events (time since boot in s, text)."""

    items: list[tuple[float, str]] = field(default_factory=list)

    def add(self, t: float, text: str) -> None:
        """Append one event (bounded)."""
        self.items.append((t, text))
        if len(self.items) > 1000:
            del self.items[:100]


class Autopilot:
    """Vehicle + IMU + EKF + controller + commander, stepped by ``step(dt)``."""

    def __init__(
        self, cfg: Config | None = None, *, clock: Clock | None = None, params: VehicleParams | None = None
    ) -> None:
        self.cfg = cfg or Config()
        clock = clock or WallClock()
        self.boot_unix_ns = clock.now_ns()
        self.vp = params or vehicle_params(load_vehicle(self.cfg.vehicle))
        self.rng = np.random.default_rng(self.cfg.seed)
        yaw0 = math.radians(self.cfg.start_yaw_deg)
        self.body = Multirotor(self.vp, np.array(self.cfg.start_position, dtype=float), yaw0)
        self.imu = Imu(self.cfg.imu, self.rng)
        self._wind_rng = np.random.default_rng([self.cfg.seed, 0x57])
        self._gust = np.zeros(3)
        self.ekf = Ekf(self.cfg.ekf)
        self.pos_ctl = PositionController(self.vp)
        self.att_ctl = AttitudeController(self.vp)
        self.rate_ctl = RateController(self.vp)
        self.mixer = Mixer(self.vp, self.body.allocation)
        self.dt_phys_ns = round(1e9 / self.cfg.physics_hz)
        self.phys_per_imu = round(self.cfg.physics_hz / self.cfg.imu_hz)
        self.t_sim_ns = 0
        self._remainder_ns = 0
        self._phys_count = 0
        self._acc_w = np.zeros(3)
        self._acc_a = np.zeros(3)
        self.motor_cmd = np.zeros(self.body.n)
        # commander state
        self.armed = False
        self.nav = NavState.HOLD
        self.landed = True
        self._ground_since: float | None = 0.0
        self._armed_at = 0.0
        self._took_off = False
        self.offboard_sp: Setpoint | None = None
        self.offboard_sp_t: float | None = None
        self._pos_invalid_since: float | None = None
        self._hold_sp = Setpoint()
        self.thrust = 0.0
        self.last_imu: ImuSample | None = None
        self.ekf_every = max(1, round(self.cfg.imu_hz / self.cfg.ekf_hz))
        self._imu_gyro = np.zeros(3)
        self._imu_acc = np.zeros(3)
        self._imu_n = 0
        self._q_out = self.ekf.x.q.copy()
        self._q_sp: F64 | None = None
        self._yaw_sp_int: float | None = None
        self._yaw_rate_ff = 0.0
        self.events = Events()
        self.failsafe: str | None = None
        self.history: list[dict[str, Any]] = []
        self.home = self.body.state.p.copy()
        self.stored_params: dict[str, float] = {}  # PX4 parameters kept but not simulated
        self._rec_period_ns = round(1e9 / self.cfg.record_hz) if self.cfg.record_hz > 0 else 0
        self._next_rec_ns = 0

    # -- time -----------------------------------------------------------------------------

    def time_us(self) -> int:
        """Autopilot clock: microseconds since boot (PX4 hrt_absolute_time)."""
        return self.t_sim_ns // 1000

    def time_s(self) -> float:
        """Seconds since boot."""
        return self.t_sim_ns / 1e9

    def unix_ns(self) -> int:
        """UNIX time of the current simulated instant."""
        return self.boot_unix_ns + self.t_sim_ns

    # -- inputs ---------------------------------------------------------------------------

    def push_vision(self, s: VisionSample) -> None:
        """An external-vision sample accepted by the MAVLink receiver (autopilot clock)."""
        self.ekf.push_vision(s)

    def set_offboard_setpoint(self, sp: Setpoint) -> None:
        """A SET_POSITION_TARGET_LOCAL_NED arrived (keeps the offboard signal alive)."""
        self.offboard_sp = sp
        self.offboard_sp_t = self.time_s()

    def offboard_signal_ok(self) -> bool:
        """A setpoint arrived within COM_OF_LOSS_T."""
        return self.offboard_sp_t is not None and self.time_s() - self.offboard_sp_t <= self.cfg.com_of_loss_t

    def set_mode(self, nav: NavState) -> CommandResult:
        """Mode switch request (MAV_CMD_DO_SET_MODE)."""
        if nav is NavState.DESCEND:
            return CommandResult(MAV_RESULT_DENIED, "descend is a failsafe state")
        if nav is NavState.OFFBOARD and not self.offboard_signal_ok():
            return CommandResult(MAV_RESULT_TEMPORARILY_REJECTED, "no offboard setpoint stream")
        if nav.name in MODES_NEEDING_POSITION and self.armed and not self.ekf.pos_valid():
            return CommandResult(MAV_RESULT_TEMPORARILY_REJECTED, "no valid local position")
        self._enter(nav, "commanded")
        return CommandResult(MAV_RESULT_ACCEPTED)

    def arm(self, arm: bool, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM."""
        if not arm:
            if not self.landed and not force:
                return CommandResult(MAV_RESULT_DENIED, "not landed")
            self._disarm("commanded")
            return CommandResult(MAV_RESULT_ACCEPTED)
        if self.armed:
            return CommandResult(MAV_RESULT_ACCEPTED)
        if not force:
            if (
                self.cfg.arm_requires_position
                and self.nav.name in MODES_NEEDING_POSITION
                and not self.ekf.pos_valid()
            ):
                return CommandResult(MAV_RESULT_DENIED, "arming denied: no valid local position")
            if self.nav is NavState.OFFBOARD and not self.offboard_signal_ok():
                return CommandResult(MAV_RESULT_DENIED, "arming denied: no offboard signal")
        self.armed = True
        self.home = self.ekf.x.p.copy()
        self._armed_at = self.time_s()
        self._took_off = False
        self.failsafe = None
        self.pos_ctl.reset()
        self.rate_ctl.reset()
        self._hold_here()
        self.events.add(self.time_s(), "armed")
        return CommandResult(MAV_RESULT_ACCEPTED)

    def land(self) -> CommandResult:
        """MAV_CMD_NAV_LAND."""
        if not self.ekf.pos_valid():
            self._enter(NavState.DESCEND, "land without position")
        else:
            self._enter(NavState.LAND, "commanded")
        return CommandResult(MAV_RESULT_ACCEPTED)

    def takeoff(self, alt_m: float | None = None) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF: climb above the current point, then hold (armed only)."""
        if not self.armed:
            return CommandResult(MAV_RESULT_TEMPORARILY_REJECTED, "takeoff needs an armed vehicle")
        if not self.ekf.pos_valid():
            return CommandResult(MAV_RESULT_TEMPORARILY_REJECTED, "no valid local position")
        alt = alt_m if alt_m is not None and math.isfinite(alt_m) and alt_m > 0 else self.cfg.mis_takeoff_alt
        p = self.ekf.x.p
        self._hold_sp = Setpoint(pos=np.array([p[0], p[1], p[2] - alt]), yaw=yaw_of(self.ekf.x.q))
        self._enter(NavState.TAKEOFF, "commanded", keep_sp=True)
        return CommandResult(MAV_RESULT_ACCEPTED)

    # -- commander internals ------------------------------------------------------------------

    def _hold_here(self) -> None:
        p = self.ekf.x.p
        self._hold_sp = Setpoint(pos=p.copy(), yaw=yaw_of(self.ekf.x.q))

    def _enter(self, nav: NavState, why: str, keep_sp: bool = False) -> None:
        if nav is not self.nav:
            self.events.add(self.time_s(), f"mode {self.nav.name} -> {nav.name} ({why})")
        if not keep_sp and nav in (NavState.HOLD, NavState.LAND, NavState.POSCTL):
            self._hold_here()
        self.nav = nav

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.events.add(self.time_s(), f"disarmed ({why})")
        self.armed = False
        self.motor_cmd[:] = 0.0
        if self.nav in (NavState.LAND, NavState.DESCEND, NavState.TAKEOFF):
            self.nav = NavState.HOLD

    def _commander(self) -> None:
        t = self.time_s()
        if not self.armed:
            return
        pos_ok = self.ekf.pos_valid()
        if pos_ok:
            self._pos_invalid_since = None
        elif self._pos_invalid_since is None:
            self._pos_invalid_since = t
        if self.nav is NavState.OFFBOARD and not self.offboard_signal_ok():
            self.failsafe = "offboard_loss"
            if not pos_ok:
                self._enter(NavState.DESCEND, "offboard lost, no position")
            elif self.cfg.com_obl_act == "hold":
                self._enter(NavState.HOLD, "offboard lost")
            else:
                self._enter(NavState.LAND, "offboard lost")
        if (
            self.nav.name in MODES_NEEDING_POSITION
            and self._pos_invalid_since is not None
            and t - self._pos_invalid_since >= self.cfg.com_pos_fs_delay
            and not self.landed
        ):
            self.failsafe = "position_loss"
            self._enter(NavState.DESCEND, "local position invalid")
        if self.nav is NavState.TAKEOFF and abs(self.ekf.x.p[2] - self._hold_sp.pos[2]) < 0.1:
            self._enter(NavState.HOLD, "takeoff done", keep_sp=True)
        # land detector and automatic disarm
        if self.landed:
            since = self._ground_since if self._ground_since is not None else t
            if self._took_off and t - since >= self.cfg.com_disarm_land:
                self._disarm("landed")
            elif not self._took_off and t - self._armed_at >= self.cfg.com_disarm_prflt:
                self._disarm("no takeoff")

    def _land_detector(self) -> None:
        t = self.time_s()
        ground = self.body.state.on_ground and self.thrust <= self.vp.hover_thrust * 1.05
        if ground:
            if self._ground_since is None:
                self._ground_since = t
            if t - self._ground_since >= 0.3 and not self.landed:
                self.landed = True
                self.events.add(t, "landed")
        else:
            self._ground_since = None
            if self.landed and not self.body.state.on_ground:
                self.landed = False
                self._took_off = True
                self.events.add(t, "takeoff detected")
        self.ekf.landed = self.landed

    # -- the loops -----------------------------------------------------------------------

    def _active_setpoint(self) -> Setpoint | None:
        if self.nav is NavState.OFFBOARD:
            return self.offboard_sp
        if self.nav is NavState.LAND:
            sp = self._hold_sp
            return Setpoint(
                pos=np.array([sp.pos[0], sp.pos[1], np.nan]),
                vel=np.array([np.nan, np.nan, self.vp.controller.land_speed]),
                yaw=sp.yaw,
            )
        if self.nav is NavState.DESCEND:
            return None
        return self._hold_sp

    def _control(self, dt: float, gyro: F64, outer: bool, dt_outer: float) -> None:
        """Rate (and attitude) loop every IMU sample; position loop when ``outer`` (EKF update)."""
        if not self.armed:
            self.motor_cmd[:] = 0.0
            self.thrust = 0.0
            self.pos_ctl.reset()
            self.rate_ctl.reset()
            self._q_sp = None
            return
        x = self.ekf.x
        w = gyro - x.bg
        if outer or self._q_sp is None:
            yaw = yaw_of(x.q)
            sp = self._active_setpoint()
            if sp is None:  # DESCEND: level, heading held, reduced hover thrust
                self._yaw_rate_ff = 0.0
                if not math.isfinite(self._hold_sp.yaw):
                    self._hold_sp = Setpoint(yaw=yaw)
                q_sp = q_from_yaw(self._hold_sp.yaw)
                thr = self.vp.hover_thrust * self.vp.controller.descend_thrust_factor
                if self.landed:
                    thr = self.vp.controller.thr_min
            else:
                if not math.isfinite(sp.yaw) and math.isfinite(sp.yaw_rate):
                    # yaw-rate setpoint: integrate a heading setpoint (PX4 offboard yawspeed)
                    base = self._yaw_sp_int if self._yaw_sp_int is not None else yaw
                    self._yaw_sp_int = base + sp.yaw_rate * dt_outer
                    self._yaw_rate_ff = sp.yaw_rate  # and fed forward to the rate loop
                    sp = Setpoint(pos=sp.pos, vel=sp.vel, acc=sp.acc, yaw=self._yaw_sp_int)
                else:
                    self._yaw_sp_int = None
                    self._yaw_rate_ff = 0.0
                q_sp, thr = self.pos_ctl.update(dt_outer, sp, x.p, x.v, yaw)
                if self.landed and thr < self.vp.hover_thrust:
                    self.pos_ctl.reset()
            self._q_sp, self.thrust = q_sp, thr
        rate_sp = self.att_ctl.update(self._q_out, self._q_sp, self._yaw_rate_ff)
        torque = self.rate_ctl.update(dt, rate_sp, w, integrate=not self.landed)
        self.motor_cmd = self.mixer.mix(self.thrust, torque)

    def _update_wind(self, dt: float) -> None:
        """Mean wind plus first-order Gauss-Markov gusts (own RNG: IMU noise stays the same)."""
        c = self.cfg
        if c.gust_sigma_mps > 0:
            a = math.exp(-dt / c.gust_tau_s)
            self._gust = a * self._gust + math.sqrt(1 - a * a) * c.gust_sigma_mps * self._wind_rng.normal(
                0, 1, 3
            )
        self.body.wind = np.asarray(c.wind_mps, dtype=float) + self._gust

    def _imu_tick(self, dt_imu: float) -> None:
        mean_w = self._acc_w / self.phys_per_imu
        mean_a = self._acc_a / self.phys_per_imu
        self._acc_w[:] = 0.0
        self._acc_a[:] = 0.0
        s = self.body.state
        imu = self.imu.sample(self.time_us(), dt_imu, mean_w, mean_a, unit_quat_to_rot(s.q))
        self.last_imu = imu
        # EKF2 runs its filter on IMU samples downsampled to ~100 Hz (EKF2_PREDICT_US);
        # between filter updates an output predictor integrates the gyro for attitude control.
        self._imu_gyro += imu.gyro
        self._imu_acc += imu.accel
        self._imu_n += 1
        outer = self._imu_n >= self.ekf_every
        if outer:
            n = self._imu_n
            self.ekf.predict(ImuSample(imu.t_us, dt_imu * n, self._imu_gyro / n, self._imu_acc / n))
            self._imu_gyro = np.zeros(3)
            self._imu_acc = np.zeros(3)
            self._imu_n = 0
            self._q_out = self.ekf.x.q
            self._land_detector()
            self._commander()
        else:
            self._q_out = quat_canonical(
                quat_multiply(self._q_out, quat_exp((imu.gyro - self.ekf.x.bg) * dt_imu))
            )
        self._control(dt_imu, imu.gyro, outer, dt_imu * self.ekf_every)

    def step(self, dt: float) -> None:
        """Advance the simulation by dt seconds (physics at physics_hz, loops at imu_hz)."""
        if dt < 0:
            raise ValueError("cannot step backwards")
        total = round(dt * 1e9) + self._remainder_ns
        n = total // self.dt_phys_ns
        self._remainder_ns = total - n * self.dt_phys_ns
        dt_phys = self.dt_phys_ns / 1e9
        for _ in range(n):
            if self._phys_count % self.phys_per_imu == 0:
                self._update_wind(dt_phys * self.phys_per_imu)
            self.body.step(dt_phys, self.motor_cmd)
            self._acc_w += self.body.state.w
            self._acc_a += self.body.state.a
            self.t_sim_ns += self.dt_phys_ns
            self._phys_count += 1
            if self._phys_count % self.phys_per_imu == 0:
                self._imu_tick(dt_phys * self.phys_per_imu)
                if self._rec_period_ns and self.t_sim_ns >= self._next_rec_ns:
                    self._next_rec_ns = self.t_sim_ns + self._rec_period_ns
                    self.history.append(self._record())

    # -- outputs ----------------------------------------------------------------------------

    def _record(self) -> dict[str, Any]:
        s = self.body.state
        x = self.ekf.x
        return {
            "t_s": self.time_s(),
            "truth_p": s.p.copy(),
            "truth_v": s.v.copy(),
            "ekf_p": x.p.copy(),
            "ekf_v": x.v.copy(),
            "pos_valid": self.ekf.pos_valid(),
            "armed": self.armed,
            "mode": self.nav.name,
        }

    def history_arrays(self) -> dict[str, np.ndarray]:
        """The recorded history (``record_hz`` > 0) as arrays: t_s (N,), truth_p (N, 3), ..."""
        if not self.history:
            return {}
        return {k: np.array([h[k] for h in self.history]) for k in self.history[0]}

    def truth(self) -> dict[str, Any]:
        """Ground truth now: p, q (T_WB), v (world), w (body), armed, times."""
        return {
            **self.body.state.snapshot(),
            "armed": self.armed,
            "t_sim_ns": self.t_sim_ns,
            "stamp_ns": self.unix_ns(),
        }

    def ekf_state(self) -> dict[str, Any]:
        """The autopilot's estimate now (what it flies on and streams over MAVLink)."""
        return self.ekf.state()

    def status(self) -> dict[str, Any]:
        """Commander status: armed, mode, landed, failsafe, custom_mode."""
        return {
            "armed": self.armed,
            "mode": self.nav.name,
            "custom_mode": self.nav.custom_mode,
            "landed": self.landed,
            "failsafe": self.failsafe,
            "offboard_signal": self.offboard_signal_ok(),
            "pos_valid": self.ekf.pos_valid(),
        }


def truth_message(ap: Autopilot, seq: int, source: str = "sim") -> dict[str, Any]:
    """The tagvio.Truth/1 message of ``ap``'s current simulated instant.

    The one builder: the sim service publishes it on ``sim/truth``, and the lockstep runner
    (same process, simulated clock) records the same message.
    """
    tr = ap.truth()
    msg = wire.header("tagvio.Truth/1", stamp_ns=tr["stamp_ns"], seq=seq, source=source)
    msg.update(
        p=[float(v) for v in tr["p"]],
        q=[float(v) for v in tr["q"]],
        v=[float(v) for v in tr["v"]],
        w=[float(v) for v in tr["w"]],
        armed=bool(tr["armed"]),
        t_sim_ns=int(tr["t_sim_ns"]),
    )
    return msg
