"""PX4-like cascaded multicopter controller (thesis 3.1.3, figures 13-16).

From the outside in, as PX4's mc_pos_control, mc_att_control and mc_rate_control:
1. position P (MPC_XY_P, MPC_Z_P) -> velocity setpoint, plus velocity feed-forward,
   saturated (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN);
2. velocity PID (MPC_*_VEL_P/I/D_ACC, derivative on the estimate) -> acceleration
   setpoint, plus acceleration feed-forward; integrator clamped and frozen while saturated;
   acceleration -> thrust vector (mass model), tilt limited (MPC_TILTMAX_AIR), collective
   thrust limited (MPC_THR_MIN/MAX);
3. attitude P on quaternions (MC_ROLL_P, MC_PITCH_P, MC_YAW_P): PX4's reduced-attitude
   law (roll/pitch first, yaw weighted by MC_YAW_WEIGHT), rates limited (MC_*RATE_MAX);
4. rate PID with gain K (the "K-PID"), integrator limit, low-pass on the derivative
   (on the measured rate, not the error), output = angular acceleration times inertia;
5. mixer: desired collective thrust and torques -> rotor thrusts through the pseudo-inverse
   of the allocation matrix; when saturated, yaw authority goes first, then the collective
   shifts, so roll and pitch keep priority.
Gains are in SI (acceleration per velocity error, angular acceleration per rate error),
so one set of gains behaves alike on vehicles of different inertia.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.sim.params import G, VehicleParams
from services.sim.quat import F64, clip, cross, norm3
from tagvio.geometry import quat_canonical, quat_conjugate, quat_multiply, rot_to_quat, unit_quat_to_rot

_NAN3 = np.full(3, np.nan)


@dataclass
class Setpoint:
    """A trajectory setpoint in the local frame (NaN = not controlled), PX4's trajectory_setpoint."""

    pos: F64 = field(default_factory=lambda: _NAN3.copy())
    vel: F64 = field(default_factory=lambda: _NAN3.copy())
    acc: F64 = field(default_factory=lambda: _NAN3.copy())
    yaw: float = math.nan
    yaw_rate: float = math.nan


def _vec_rot(a: F64, b: F64) -> F64:
    """Shortest rotation quaternion taking unit vector a to unit vector b."""
    c = cross(a, b)
    d = float(a @ b)
    q = np.array([1.0 + d, c[0], c[1], c[2]])
    n = math.sqrt(float(q @ q))
    if n < 1e-9:
        return np.array([0.0, 1.0, 0.0, 0.0])
    return q / n


class PositionController:
    """Stages 1-2: setpoint + estimate -> thrust vector and attitude setpoint."""

    def __init__(self, vp: VehicleParams) -> None:
        self.vp = vp
        self.c = vp.controller
        self.i_vel = np.zeros(3)
        self.prev_v: F64 | None = None
        self.dv_filt = np.zeros(3)
        self.thrust_max_total = vp.dynamics.n_motors * vp.dynamics.motor_max_thrust_n

    def reset(self) -> None:
        """Clear integrators (on arming or a mode change)."""
        self.i_vel[:] = 0.0
        self.prev_v = None
        self.dv_filt[:] = 0.0

    def update(self, dt: float, sp: Setpoint, p: F64, v: F64, yaw: float) -> tuple[F64, float]:
        """Returns (q_sp attitude setpoint, collective thrust fraction)."""
        c = self.c
        v_sp = np.where(np.isfinite(sp.vel), sp.vel, 0.0)
        has_pos = np.isfinite(sp.pos)
        kp = np.array([c.pos_p_xy, c.pos_p_xy, c.pos_p_z])
        v_sp = v_sp + np.where(has_pos, kp * (np.where(has_pos, sp.pos, 0.0) - p), 0.0)
        vxy = math.hypot(v_sp[0], v_sp[1])
        if vxy > c.vel_max_xy:
            v_sp[:2] *= c.vel_max_xy / vxy
        v_sp[2] = min(max(v_sp[2], -c.vel_max_up), c.vel_max_down)

        if self.prev_v is None:
            self.prev_v = v.copy()
        dv = (v - self.prev_v) / dt
        self.prev_v = v.copy()
        a_lp = 1.0 - math.exp(-dt * 2 * math.pi * 5.0)
        self.dv_filt += a_lp * (dv - self.dv_filt)
        # axes with neither a position nor a velocity setpoint: acceleration only (PX4)
        vel_ctl = has_pos | np.isfinite(sp.vel)
        e = np.where(vel_ctl, v_sp - v, 0.0)
        P = np.array([c.vel_p_xy, c.vel_p_xy, c.vel_p_z])
        Ki = np.array([c.vel_i_xy, c.vel_i_xy, c.vel_i_z])
        D = np.array([c.vel_d_xy, c.vel_d_xy, c.vel_d_z])
        acc = np.where(vel_ctl, P * e + self.i_vel - D * self.dv_filt, 0.0)
        acc = acc + np.where(np.isfinite(sp.acc), sp.acc, 0.0)
        axy = math.hypot(acc[0], acc[1])
        if axy > c.acc_max_xy:
            acc[:2] *= c.acc_max_xy / axy

        # acceleration -> thrust vector (world): F = m (acc - g e3); body z points along -F
        f = acc - np.array([0.0, 0.0, G])
        if f[2] > -0.1 * G:  # never ask for less than 10 % g upward specific force
            f[2] = -0.1 * G
        b3 = -f / norm3(f)
        tilt = math.acos(min(1.0, max(-1.0, b3[2])))
        tmax = math.radians(c.tilt_max_deg)
        saturated = False
        if tilt > tmax:
            h = math.hypot(b3[0], b3[1])
            b3 = np.array([b3[0] / h * math.sin(tmax), b3[1] / h * math.sin(tmax), math.cos(tmax)])
            saturated = True
        thrust_n = float(-f @ b3) * self.vp.mass_kg
        thr = thrust_n / self.thrust_max_total
        if thr > c.thr_max or thr < c.thr_min:
            saturated = True
            thr = min(max(thr, c.thr_min), c.thr_max)
        if not saturated:
            self.i_vel += Ki * e * dt
            self.i_vel = clip(self.i_vel, -c.vel_i_limit, c.vel_i_limit)
        yaw_sp = sp.yaw if math.isfinite(sp.yaw) else yaw
        return body_z_to_attitude(b3, yaw_sp), thr


def body_z_to_attitude(b3: F64, yaw: float) -> F64:
    """Attitude whose body z axis is b3 (world) with heading yaw (PX4 bodyzToAttitude)."""
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    b1 = cross(y_c, b3)
    n = norm3(b1)
    if n < 1e-6:
        b1 = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    else:
        b1 /= n
    b2 = cross(b3, b1)
    return rot_to_quat(np.column_stack([b1, b2, b3]))


class AttitudeController:
    """Stage 3: PX4's quaternion attitude P law."""

    def __init__(self, vp: VehicleParams) -> None:
        c = vp.controller
        kr, kp, ky = c.att_p
        self.yaw_w = min(1.0, max(0.0, 2.0 * ky / (kr + kp)))
        self.gain = np.array([kr, kp, kr if self.yaw_w > 0 else 0.0])
        self.rate_max = np.radians([c.rate_max_deg_s[0], c.rate_max_deg_s[0], c.rate_max_deg_s[1]])

    def update(self, q: F64, qd: F64, yaw_rate_ff: float = 0.0) -> F64:
        """Body-rate setpoint (rad/s) from the attitude q and its setpoint qd."""
        e_z = unit_quat_to_rot(q)[:, 2]
        e_z_d = unit_quat_to_rot(qd)[:, 2]
        qd_red = _vec_rot(e_z, e_z_d)
        singular = abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5
        qd_red = qd if singular else quat_multiply(qd_red, q)
        q_mix = quat_canonical(quat_multiply(quat_conjugate(qd_red), qd))
        w = min(1.0, max(-1.0, q_mix[0]))
        z = min(1.0, max(-1.0, q_mix[3]))
        qd_eff = quat_multiply(
            qd_red,
            np.array([math.cos(self.yaw_w * math.acos(w)), 0.0, 0.0, math.sin(self.yaw_w * math.asin(z))]),
        )
        qe = quat_multiply(quat_conjugate(q), qd_eff)
        eq = 2.0 * (qe[1:] if qe[0] >= 0 else -qe[1:])
        rate = eq * self.gain
        if yaw_rate_ff:
            rate = rate + unit_quat_to_rot(quat_conjugate(q))[:, 2] * yaw_rate_ff
        return clip(rate, -self.rate_max, self.rate_max)


class RateController:
    """Stage 4: K-PID on body rates -> torque (N m)."""

    def __init__(self, vp: VehicleParams) -> None:
        c = vp.controller
        self.J = vp.inertia
        self.P = np.array(c.rate_p)
        self.I = np.array(c.rate_i)
        self.D = np.array(c.rate_d)
        self.i_lim = c.rate_i_limit
        self.cut = c.rate_d_cutoff_hz
        self.integ = np.zeros(3)
        self.prev_w: F64 | None = None
        self.dw = np.zeros(3)

    def reset(self) -> None:
        """Clear the integrator."""
        self.integ[:] = 0.0
        self.prev_w = None
        self.dw[:] = 0.0

    def update(self, dt: float, rate_sp: F64, w: F64, integrate: bool = True) -> F64:
        """Torque demand (body, N m)."""
        if self.prev_w is None:
            self.prev_w = w.copy()
        a = 1.0 - math.exp(-dt * 2 * math.pi * self.cut)
        self.dw += a * ((w - self.prev_w) / dt - self.dw)
        self.prev_w = w.copy()
        e = rate_sp - w
        if integrate:
            self.integ = clip(self.integ + self.I * e * dt, -self.i_lim, self.i_lim)
        alpha = self.P * e + self.integ - self.D * self.dw
        return self.J @ alpha + cross(w, self.J @ w)


class Mixer:
    """Stage 5: collective thrust + torques -> rotor commands in [0, 1]."""

    def __init__(self, vp: VehicleParams, allocation: F64) -> None:
        self.t_max = vp.dynamics.motor_max_thrust_n
        self.total_max = vp.dynamics.n_motors * self.t_max
        self.pinv = np.linalg.pinv(allocation)
        self.saturated = False

    def mix(self, thrust_frac: float, torque: F64) -> F64:
        """Rotor commands (thrust fractions of one rotor's maximum)."""
        base = self.pinv[:, 0] * thrust_frac * self.total_max
        rp = self.pinv[:, 1:3] @ torque[:2]
        yw = self.pinv[:, 3] * torque[2]
        tm = self.t_max
        self.saturated = False
        T = base + rp
        span = T.max() - T.min()
        if span > tm:  # roll/pitch alone exceed the range: scale them
            rp *= tm / span
            T = base + rp
            self.saturated = True
        if T.max() > tm:
            T -= T.max() - tm
            self.saturated = True
        if T.min() < 0:
            T -= T.min()
            self.saturated = True
        # yaw with whatever authority is left
        s = 1.0
        for ti, yi in zip(T, yw, strict=True):
            if yi > 1e-12:
                s = min(s, (tm - ti) / yi)
            elif yi < -1e-12:
                s = min(s, -ti / yi)
        if s < 1.0:
            self.saturated = True
        T = T + max(0.0, s) * yw
        return clip(T / tm, 0.0, 1.0)
