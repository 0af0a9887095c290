"""An EKF2-like estimator: IMU prediction, external-vision position and yaw fusion.

Error-state EKF with 15 error states (position, velocity, body-frame attitude error, accel
bias, gyro bias) around a nominal state (p_W, v_W, q_WB, b_a, b_g), predicted at the IMU
rate (250 Hz) exactly like EKF2's strapdown step, with EKF2's process noise parameters
(EKF2_ACC_NOISE, EKF2_GYR_NOISE, EKF2_ACC_B_NOISE, EKF2_GYR_B_NOISE).

Delayed fusion horizon: a vision sample measured at ``t_sample`` is fused at
``t_sample - EKF2_EV_DELAY`` (EKF2 subtracts the configured delay from the stamp it got
from the MAVLink receiver). The filter keeps a ring of past states and covariances (the
"fusion time horizon", ``buffer_s``); it rewinds to the state at the measurement time,
fuses there, and re-predicts through the buffered IMU samples to now, so a late
measurement corrects the past, not the present. Samples older than the ring are rejected
(``ev_too_old``), so are samples older than one already fused (``ev_out_of_order``, EKF2's
time-ordered buffer); samples from the future wait (and are dropped beyond 1 s).

Per measurement (EV_CTRL bits: 0 horizontal position, 1 vertical position, 2 velocity,
3 yaw; velocity in the local frame, or in the body frame through the estimated attitude):
- noise: the message's variances lower-bounded by EKF2_EVP_NOISE / EKF2_EVA_NOISE
  (EKF2_EV_NOISE_MD = 0), or the parameters alone (EV_NOISE_MD = 1, or covariance
  absent/NaN, or the NAIVE estimator type whose covariance PX4 drops);
- innovation gates (EKF2_EVP_GATE, EKF2_EVA_GATE, in standard deviations): horizontal
  and vertical position and yaw are each rejected when innov^2 > gate^2 * S;
- starting fusion (first sample, after a timeout, or a reset_counter change) resets the
  position (and yaw) to the measurement instead of fusing it; rejected for longer than
  ``reset_timeout_s`` also resets (EKF2 reset_timeout_max).
Position validity: aided (fused within EKF2_NOAID_TOUT) and eph below ``eph_max``.
Without aiding it fuses a fake position (EKF2's fake-pos fusion: holds still on the
ground, EKF2_NOAID_NOISE in the air) so dead reckoning cannot diverge numerically.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.sim.imu import ImuSample
from services.sim.params import G
from services.sim.quat import F64, clip, wrap_pi, yaw_of
from tagvio.geometry import quat_canonical, quat_exp, quat_multiply, skew, unit_quat_to_rot

_E3G = np.array([0.0, 0.0, G])
_I3 = np.eye(3)


@dataclass(frozen=True)
class EkfParams:
    """EKF2 parameters (names in brackets), SI units."""

    ev_ctrl: int = 15  # [EKF2_EV_CTRL] bits: 1 hpos, 2 vpos, 4 vel, 8 yaw (PX4 default 15)
    ev_delay_ms: float = 0.0  # [EKF2_EV_DELAY]
    ev_noise_md: int = 0  # [EKF2_EV_NOISE_MD] 0: message variance (lower-bounded), 1: params
    evp_noise: float = 0.1  # [EKF2_EVP_NOISE] m
    eva_noise: float = 0.05  # [EKF2_EVA_NOISE] rad
    evv_noise: float = 0.1  # [EKF2_EVV_NOISE] m/s
    evp_gate: float = 5.0  # [EKF2_EVP_GATE] SD
    evv_gate: float = 3.0  # [EKF2_EVV_GATE] SD
    eva_gate: float = 5.0  # [EKF2_EVA_GATE] SD
    ev_qmin: int = 0  # [EKF2_EV_QMIN]
    acc_noise: float = 0.35  # [EKF2_ACC_NOISE] m/s^2
    gyr_noise: float = 0.015  # [EKF2_GYR_NOISE] rad/s
    acc_b_noise: float = 0.003  # [EKF2_ACC_B_NOISE] m/s^3
    gyr_b_noise: float = 0.001  # [EKF2_GYR_B_NOISE] rad/s^2
    noaid_tout_s: float = 5.0  # [EKF2_NOAID_TOUT]
    noaid_noise: float = 10.0  # [EKF2_NOAID_NOISE] m, fake-pos noise in the air
    reset_timeout_s: float = 7.0  # EKF2 reset_timeout_max
    eph_max: float = 5.0  # [COM_POS_FS_EPH] m, position invalid above
    buffer_s: float = 0.5  # fusion time horizon kept for delayed measurements
    acc_bias_lim: float = 0.4  # [EKF2_ABL_LIM] m/s^2
    gyro_bias_lim: float = 0.15  # rad/s


@dataclass(frozen=True)
class VisionSample:
    """External-vision measurement as EKF2 gets it (pose frame already local NED/FRD)."""

    t_us: int  # timestamp_sample in the autopilot clock (us since boot)
    p: F64  # position, m (NaN entries: not measured)
    q: F64 | None  # attitude [w,x,y,z] body -> local, or None
    pos_var: F64 | None  # per-axis variance m^2, or None (use the parameter)
    yaw_var: float | None
    quality: int
    reset_counter: int
    source: str = "vision"
    vel: F64 | None = None  # velocity, m/s, or None (NaN in the message)
    vel_frame: str = "local"  # "local" (LOCAL_NED/FRD child frame) or "body" (BODY_FRD)
    vel_var: F64 | None = None


@dataclass
class _Nominal:
    p: F64
    v: F64
    q: F64
    ba: F64
    bg: F64

    def copy(self) -> _Nominal:
        return _Nominal(self.p.copy(), self.v.copy(), self.q.copy(), self.ba.copy(), self.bg.copy())


@dataclass
class _Slot:
    t_us: int
    imu: ImuSample
    x: _Nominal
    P: F64


@dataclass
class EkfCounters:
    """What happened to the measurements (reported in Health and to tests)."""

    ev_fused: int = 0
    ev_rejected_gate: int = 0
    ev_rejected_quality: int = 0
    ev_too_old: int = 0
    ev_out_of_order: int = 0
    ev_future_dropped: int = 0
    ev_resets: int = 0
    yaw_fused: int = 0
    yaw_rejected_gate: int = 0
    vel_fused: int = 0
    vel_rejected_gate: int = 0
    last_innov: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def totals(self) -> dict[str, int]:
        """The counts as Health counter names (``ekf.ev_fused``, ...)."""
        return {f"ekf.{k}": v for k, v in vars(self).items() if isinstance(v, int)}


class Ekf:
    """The estimator; feed ``predict(imu)`` every IMU sample and ``push_vision`` on arrival."""

    def __init__(self, params: EkfParams) -> None:
        self.prm = params
        self.x = _Nominal(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3))
        self.P = np.diag([1.0] * 3 + [0.25] * 3 + [0.1, 0.1, 1.0] + [0.1**2] * 3 + [0.01**2] * 3)
        self.t_us = 0
        self.tilt_aligned = False
        self.ring: deque[_Slot] = deque()
        self.pending: list[VisionSample] = []
        self.counters = EkfCounters()
        self.last_pos_fuse_us: int | None = None
        self.last_yaw_fuse_us: int | None = None
        self.last_ev_time_us: int | None = None
        self.first_reject_us: int | None = None
        self.reset_counter: int | None = None
        self.pos_reset_count = 0
        self.landed = True
        self._fake_pos = np.zeros(3)
        self._was_aided = False
        self._next_fake_us = 0
        self._F = np.eye(15)
        self._F_dt = -1.0
        self._Q = np.zeros((15, 15))

    # -- time update ---------------------------------------------------------------------

    def _predict(self, x: _Nominal, P: F64, imu: ImuSample) -> tuple[_Nominal, F64]:
        dt = imu.dt
        f = imu.accel - x.ba
        w = imu.gyro - x.bg
        R = unit_quat_to_rot(x.q)
        a = R @ f + _E3G
        xn = _Nominal(
            x.p + x.v * dt + 0.5 * a * dt * dt,
            x.v + a * dt,
            quat_canonical(quat_multiply(x.q, quat_exp(w * dt))),
            x.ba,
            x.bg,
        )
        F = self._F
        if dt != self._F_dt:  # blocks that depend on dt only
            self._F_dt = dt
            F[0:3, 3:6] = _I3 * dt
            F[6:9, 12:15] = -_I3 * dt
            pr = self.prm
            q = np.zeros(15)
            q[3:6] = (pr.acc_noise * dt) ** 2
            q[6:9] = (pr.gyr_noise * dt) ** 2
            q[9:12] = pr.acc_b_noise**2 * dt
            q[12:15] = pr.gyr_b_noise**2 * dt
            self._Q = np.diag(q)
        F[3:6, 6:9] = -(R @ skew(f)) * dt
        F[3:6, 9:12] = -R * dt
        F[6:9, 6:9] = _I3 - skew(w) * dt
        Pn = F @ P @ F.T + self._Q
        return xn, Pn

    def predict(self, imu: ImuSample) -> None:
        """One IMU step; then fuse every pending vision sample whose time has come."""
        if not self.tilt_aligned:
            self._align_tilt(imu.accel)
        self.x, self.P = self._predict(self.x, self.P, imu)
        self.t_us = imu.t_us
        self.ring.append(_Slot(imu.t_us, imu, self.x.copy(), self.P.copy()))
        horizon_us = self.prm.buffer_s * 1e6
        while self.ring and self.ring[0].t_us < imu.t_us - horizon_us:
            self.ring.popleft()
        self._process_pending()
        aided = self.aided()
        if not aided:
            if self._was_aided:
                self._fake_pos = self.x.p.copy()
            if self.t_us >= self._next_fake_us:  # EKF2 fuses fake position at ~5 Hz
                self._next_fake_us = self.t_us + 200_000
                self._fuse_fake_pos()
        self._was_aided = aided

    def _align_tilt(self, f: F64) -> None:
        roll = math.atan2(-f[1], -f[2])
        pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
        cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
        self.x.q = np.array([cr * cp, sr * cp, cr * sp, -sr * sp])
        self.tilt_aligned = True

    # -- measurements -----------------------------------------------------------------------

    def push_vision(self, s: VisionSample) -> None:
        """Queue an EV sample (already accepted by the MAVLink receiver's rules)."""
        if s.quality < self.prm.ev_qmin:
            self.counters.ev_rejected_quality += 1
            return
        self.pending.append(s)

    def _meas_time(self, s: VisionSample) -> int:
        return int(s.t_us - self.prm.ev_delay_ms * 1000.0)

    def _process_pending(self) -> None:
        if not self.pending:
            return
        keep: list[VisionSample] = []
        due: list[VisionSample] = []
        for s in self.pending:
            tm = self._meas_time(s)
            if tm <= self.t_us:
                due.append(s)
            elif tm > self.t_us + 1_000_000:
                self.counters.ev_future_dropped += 1
            else:
                keep.append(s)
        self.pending = keep
        for s in sorted(due, key=self._meas_time):
            self._fuse_delayed(s)

    def _fuse_delayed(self, s: VisionSample) -> None:
        tm = self._meas_time(s)
        if self.last_ev_time_us is not None and tm <= self.last_ev_time_us:
            # EKF2 buffers observations in time order: an older sample than one already
            # used is dropped (re-fusing the past would also undo the newer fusion)
            self.counters.ev_out_of_order += 1
            return
        idx = None
        for i in range(len(self.ring) - 1, -1, -1):
            if self.ring[i].t_us <= tm:
                idx = i
                break
        if idx is None:
            if not self.ring or self.t_us - tm > self.prm.buffer_s * 1e6:
                self.counters.ev_too_old += 1
                return
            idx = 0  # just after boot: the ring does not reach back that far yet
        slot = self.ring[idx]
        x, P = slot.x.copy(), slot.P.copy()
        x, P = self._fuse_ev(x, P, s, tm)
        slot.x, slot.P = x.copy(), P.copy()
        for j in range(idx + 1, len(self.ring)):
            x, P = self._predict(x, P, self.ring[j].imu)
            self.ring[j].x, self.ring[j].P = x.copy(), P.copy()
        self.x, self.P = x, P

    def _ev_pos_var(self, s: VisionSample) -> F64:
        floor = self.prm.evp_noise**2
        if self.prm.ev_noise_md == 0 and s.pos_var is not None and np.all(np.isfinite(s.pos_var)):
            return np.maximum(s.pos_var, floor)
        return np.full(3, floor)

    def _ev_yaw_var(self, s: VisionSample) -> float:
        floor = self.prm.eva_noise**2
        if self.prm.ev_noise_md == 0 and s.yaw_var is not None and math.isfinite(s.yaw_var):
            return max(s.yaw_var, floor)
        return floor

    def _fuse_ev(self, x: _Nominal, P: F64, s: VisionSample, tm: int) -> tuple[_Nominal, F64]:
        pr = self.prm
        c = self.counters
        starting = (
            self.last_pos_fuse_us is None
            or tm - self.last_pos_fuse_us > pr.noaid_tout_s * 1e6
            or (self.reset_counter is not None and s.reset_counter != self.reset_counter)
        )
        self.reset_counter = s.reset_counter
        self.last_ev_time_us = tm
        use_h = bool(pr.ev_ctrl & 1) and np.all(np.isfinite(s.p[:2]))
        use_v = bool(pr.ev_ctrl & 2) and math.isfinite(s.p[2])
        use_yaw = bool(pr.ev_ctrl & 8) and s.q is not None and np.all(np.isfinite(s.q))
        var = self._ev_pos_var(s)
        rejected_too_long = (
            self.first_reject_us is not None and tm - self.first_reject_us > pr.reset_timeout_s * 1e6
        )
        if starting or rejected_too_long:
            if use_yaw and s.q is not None:
                x, P = self._reset_yaw(x, P, yaw_of(s.q), self._ev_yaw_var(s))
                self.last_yaw_fuse_us = tm
            if use_h or use_v:
                axes = [i for i, ok in ((0, use_h), (1, use_h), (2, use_v)) if ok]
                for i in axes:
                    x.p[i] = s.p[i]
                    P[i, :] = 0.0
                    P[:, i] = 0.0
                    P[i, i] = var[i]
                self.last_pos_fuse_us = tm
                self.pos_reset_count += 1
                c.ev_resets += 1
                self.first_reject_us = None
            return x, P
        if use_yaw and s.q is not None:
            x, P = self._fuse_yaw(x, P, yaw_of(s.q), self._ev_yaw_var(s), tm)
        if pr.ev_ctrl & 4 and s.vel is not None and np.all(np.isfinite(s.vel)):
            x, P = self._fuse_vel(x, P, s)
        fused_any = False
        rejected_any = False
        for group, ok in (((0, 1), use_h), ((2,), use_v)):
            if not ok:
                continue
            idx = list(group)
            H = np.zeros((len(idx), 15))
            for r, i in enumerate(idx):
                H[r, i] = 1.0
            y = s.p[idx] - x.p[idx]
            S = H @ P @ H.T + np.diag(var[idx])
            ratio = y**2 / (pr.evp_gate**2 * np.diag(S))
            for r, i in enumerate(idx):
                c.last_innov[i] = float(y[r])
            if np.any(ratio > 1.0):
                rejected_any = True
                continue
            x, P = self._update(x, P, H, y, np.diag(var[idx]))
            fused_any = True
        if fused_any:
            self.last_pos_fuse_us = tm
            c.ev_fused += 1
        if rejected_any:  # horizontal and vertical are gated separately, as EKF2 does
            c.ev_rejected_gate += 1
            if self.first_reject_us is None:
                self.first_reject_us = tm
        else:
            self.first_reject_us = None
        return x, P

    def _fuse_vel(self, x: _Nominal, P: F64, s: VisionSample) -> tuple[_Nominal, F64]:
        """EV velocity: local frame as is; body frame through the estimated attitude."""
        floor = self.prm.evv_noise**2
        var = np.full(3, floor)
        if self.prm.ev_noise_md == 0 and s.vel_var is not None and np.all(np.isfinite(s.vel_var)):
            var = np.maximum(s.vel_var, floor)
        assert s.vel is not None
        H = np.zeros((3, 15))
        if s.vel_frame == "body":  # z = R^T v: d z / d dv = R^T, d z / d dtheta = [R^T v]x
            R = unit_quat_to_rot(x.q)
            vb = R.T @ x.v
            H[:, 3:6] = R.T
            H[:, 6:9] = skew(vb)
            y = s.vel - vb
        else:
            H[:, 3:6] = _I3
            y = s.vel - x.v
        Rm = np.diag(var)
        S = H @ P @ H.T + Rm
        if np.any(y**2 > self.prm.evv_gate**2 * np.diag(S)):
            self.counters.vel_rejected_gate += 1
            return x, P
        self.counters.vel_fused += 1
        return self._update(x, P, H, y, Rm)

    def _yaw_jacobian(self, q: F64) -> F64:
        H = np.zeros((1, 15))
        y0 = yaw_of(q)
        eps = 1e-6
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            H[0, 6 + k] = wrap_pi(yaw_of(quat_multiply(q, quat_exp(d))) - y0) / eps
        return H

    def _fuse_yaw(self, x: _Nominal, P: F64, yaw: float, var: float, tm: int) -> tuple[_Nominal, F64]:
        H = self._yaw_jacobian(x.q)
        y = np.array([wrap_pi(yaw - yaw_of(x.q))])
        S = float((H @ P @ H.T)[0, 0]) + var
        if y[0] ** 2 > self.prm.eva_gate**2 * S:
            self.counters.yaw_rejected_gate += 1
            return x, P
        self.counters.yaw_fused += 1
        self.last_yaw_fuse_us = tm
        return self._update(x, P, H, y, np.array([[var]]))

    def _reset_yaw(self, x: _Nominal, P: F64, yaw: float, var: float) -> tuple[_Nominal, F64]:
        dyaw = wrap_pi(yaw - yaw_of(x.q))
        qz = np.array([math.cos(dyaw / 2), 0.0, 0.0, math.sin(dyaw / 2)])
        x.q = quat_canonical(quat_multiply(qz, x.q))
        Rz = unit_quat_to_rot(qz)
        x.v = Rz @ x.v
        P[6:9, :] = 0.0
        P[:, 6:9] = 0.0
        P[6, 6] = P[7, 7] = 0.02
        P[8, 8] = var
        return x, P

    def _update(self, x: _Nominal, P: F64, H: F64, y: F64, Rm: F64) -> tuple[_Nominal, F64]:
        S = H @ P @ H.T + Rm
        K = P @ H.T @ np.linalg.inv(S)
        dx = K @ y
        x.p = x.p + dx[0:3]
        x.v = x.v + dx[3:6]
        x.q = quat_canonical(quat_multiply(x.q, quat_exp(dx[6:9])))
        x.ba = clip(x.ba + dx[9:12], -self.prm.acc_bias_lim, self.prm.acc_bias_lim)
        x.bg = clip(x.bg + dx[12:15], -self.prm.gyro_bias_lim, self.prm.gyro_bias_lim)
        IKH = np.eye(15) - K @ H
        P = IKH @ P @ IKH.T + K @ Rm @ K.T
        return x, 0.5 * (P + P.T)

    def _fuse_fake_pos(self) -> None:
        """EKF2's fake position fusion while no horizontal aiding is active."""
        noise = 0.5 if self.landed else self.prm.noaid_noise
        H = np.zeros((3, 15))
        H[0:3, 0:3] = _I3
        y = self._fake_pos - self.x.p
        if not self.landed:
            y[:] = 0.0  # in the air: only bounds the variance (EKF2 fuses a zero innovation)
        self.x, self.P = self._update(self.x, self.P, H, y, np.eye(3) * noise**2)
        # fake velocity: the vehicle on the ground is still
        if self.landed:
            Hv = np.zeros((3, 15))
            Hv[0:3, 3:6] = _I3
            self.x, self.P = self._update(self.x, self.P, Hv, -self.x.v, np.eye(3) * 0.1**2)

    # -- outputs -------------------------------------------------------------------------

    def aided(self) -> bool:
        """Horizontal position aiding active (fused within EKF2_NOAID_TOUT)."""
        return (
            self.last_pos_fuse_us is not None
            and self.t_us - self.last_pos_fuse_us <= self.prm.noaid_tout_s * 1e6
        )

    def eph(self) -> float:
        """Horizontal position standard deviation, m."""
        return math.sqrt(max(self.P[0, 0], self.P[1, 1]))

    def epv(self) -> float:
        """Vertical position standard deviation, m."""
        return math.sqrt(self.P[2, 2])

    def pos_valid(self) -> bool:
        """Local position usable by position control (EKF2 xy_valid and COM_POS_FS_EPH)."""
        return self.aided() and self.eph() < self.prm.eph_max

    def state(self) -> dict[str, Any]:
        """Estimate at the current time (position, velocity, q, biases, variances, flags)."""
        return {
            "t_us": self.t_us,
            "p": self.x.p.copy(),
            "v": self.x.v.copy(),
            "q": self.x.q.copy(),
            "accel_bias": self.x.ba.copy(),
            "gyro_bias": self.x.bg.copy(),
            "pos_var": np.diag(self.P)[0:3].copy(),
            "vel_var": np.diag(self.P)[3:6].copy(),
            "att_var": np.diag(self.P)[6:9].copy(),
            "aided": self.aided(),
            "pos_valid": self.pos_valid(),
            "reset_count": self.pos_reset_count,
        }
