"""Multirotor rigid-body dynamics (thesis eq. 1, Newton-Euler) with rotor lag, drag and a floor.

World frame W = the tag map frame: z DOWN (local NED/FRD-like); body frame B: FRD at the
centre of mass. State: position p_W, velocity v_W, attitude q (body -> world, [w,x,y,z]),
body rate w_B, rotor speeds omega_i.

    m dv/dt = m g e3 + R (F_thrust + F_drag,B)          (1a, z down: gravity is +g e3)
    J dw/dt = -w x J w + tau_rotors + tau_drag           (1b)

Drag acts on the airspeed v - wind (``wind`` set by the autopilot's environment model).
Each rotor i at r_i makes thrust T_i = k_f omega_i^2 along body -z and reaction torque
s_i k_m T_i about body z; omega_i follows its command with a first-order lag tau_m
(motor lag). Drag: linear per body axis plus quadratic in airspeed, and rotational damping.
The floor z = -clearance holds the vehicle up (no penetration, no bounce, friction stops it).
Integration: semi-implicit Euler at the physics rate (500 Hz default), quaternion by the
exponential map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.sim.params import G, VehicleParams
from services.sim.quat import F64, clip
from tagvio.geometry import quat_canonical, quat_exp, quat_multiply


@dataclass
class RigidState:
    """True state of the vehicle."""

    p: F64 = field(default_factory=lambda: np.zeros(3))
    v: F64 = field(default_factory=lambda: np.zeros(3))
    q: F64 = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    w: F64 = field(default_factory=lambda: np.zeros(3))
    a: F64 = field(default_factory=lambda: np.zeros(3))  # last true acceleration (world)
    on_ground: bool = True

    def snapshot(self) -> dict[str, Any]:
        """p, q (T_WB), v (world), w (body) as copies, and on_ground: the truth an autopilot reports."""
        return {
            "p": self.p.copy(),
            "q": self.q.copy(),
            "v": self.v.copy(),
            "w": self.w.copy(),
            "on_ground": self.on_ground,
        }


class Multirotor:
    """The simulated airframe: call ``step(dt, motor_cmd)`` with commands in [0, 1] per rotor."""

    def __init__(self, params: VehicleParams, p0: F64, yaw0: float = 0.0) -> None:
        self.params = params
        d = params.dynamics
        self.m = params.mass_kg
        self.J = params.inertia
        self.J_inv = np.linalg.inv(self.J)
        self._Jd = tuple(float(j) for j in params.dynamics.inertia_kgm2)
        self.r, self.spin = d.motor_layout()
        self.n = d.n_motors
        self.floor_z = -d.ground_clearance_m
        self.state = RigidState()
        self.state.p = np.array(p0, dtype=float)
        self.state.p[2] = max(self.state.p[2], -1e9)
        if self.state.p[2] >= self.floor_z:
            self.state.p[2] = self.floor_z
        self.state.q = np.array([math.cos(yaw0 / 2), 0.0, 0.0, math.sin(yaw0 / 2)])
        self.omega = np.zeros(self.n)
        self.wind = np.zeros(3)  # air velocity in W, m/s (set by the environment)
        # allocation: [T_total; tau_x; tau_y; tau_z] = A @ T_i
        A = np.zeros((4, self.n))
        A[0] = 1.0
        A[1] = -self.r[:, 1]
        A[2] = self.r[:, 0]
        A[3] = self.spin * d.torque_coeff_m
        self.allocation = A

    def thrusts(self) -> F64:
        """Current rotor thrusts T_i, N."""
        return self.params.dynamics.thrust_coeff * self.omega**2

    def step(self, dt: float, motor_cmd: F64) -> None:
        """Advance the true state by dt seconds; motor_cmd in [0, 1] (thrust fraction).

        Written with scalar arithmetic: this runs at the physics rate and numpy's per-call
        overhead on 3-vectors would dominate.
        """
        d = self.params.dynamics
        s = self.state
        u = clip(motor_cmd, 0.0, 1.0)
        alpha = 1.0 - math.exp(-dt / d.motor_time_constant_s)
        self.omega += alpha * (np.sqrt(u) * d.motor_omega_max_rad_s - self.omega)
        thrust, tx, ty, tz = (self.allocation @ (d.thrust_coeff * self.omega * self.omega)).tolist()
        qw, qx, qy, qz = s.q.tolist()
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qw * qz)
        r02 = 2 * (qx * qz + qw * qy)
        r10 = 2 * (qx * qy + qw * qz)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r12 = 2 * (qy * qz - qw * qx)
        r20 = 2 * (qx * qz - qw * qy)
        r21 = 2 * (qy * qz + qw * qx)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        vx, vy, vz = s.v.tolist()
        wnx, wny, wnz = self.wind.tolist()
        ax_, ay_, az_ = vx - wnx, vy - wny, vz - wnz  # airspeed (world)
        bx = r00 * ax_ + r10 * ay_ + r20 * az_
        by = r01 * ax_ + r11 * ay_ + r21 * az_
        bz = r02 * ax_ + r12 * ay_ + r22 * az_
        speed = math.sqrt(bx * bx + by * by + bz * bz)
        cl0, cl1, cl2 = d.drag_linear_n_s_m
        cq = d.drag_quadratic_n_s2_m2 * speed
        fx = -(cl0 + cq) * bx
        fy = -(cl1 + cq) * by
        fz = -(cl2 + cq) * bz - thrust
        m = self.m
        ax = (r00 * fx + r01 * fy + r02 * fz) / m
        ay = (r10 * fx + r11 * fy + r12 * fz) / m
        az = (r20 * fx + r21 * fy + r22 * fz) / m + G
        wx, wy, wz = s.w.tolist()
        cr = d.drag_rotational_nm_s
        Jx, Jy, Jz = self._Jd
        # J w_dot = tau - w x J w  (diagonal J)
        dwx = (tx - cr * wx - (wy * Jz * wz - wz * Jy * wy)) / Jx
        dwy = (ty - cr * wy - (wz * Jx * wx - wx * Jz * wz)) / Jy
        dwz = (tz - cr * wz - (wx * Jy * wy - wy * Jx * wx)) / Jz
        nvx, nvy, nvz = vx + ax * dt, vy + ay * dt, vz + az * dt
        nwx, nwy, nwz = wx + dwx * dt, wy + dwy * dt, wz + dwz * dt
        px, py, pz = s.p.tolist()
        px, py, pz = px + nvx * dt, py + nvy * dt, pz + nvz * dt
        q_new = quat_canonical(quat_multiply(s.q, quat_exp(np.array([nwx * dt, nwy * dt, nwz * dt]))))
        on_ground = False
        if pz >= self.floor_z:
            # contact: the floor pushes back; resting when thrust cannot lift the vehicle
            on_ground = True
            pz = self.floor_z
            nvz = min(nvz, 0.0)
            if az >= 0:  # pressed onto the floor: friction and a level, still body
                nvx = nvy = nvz = 0.0
                nwx = nwy = nwz = 0.0
                yaw = math.atan2(
                    2 * (q_new[0] * q_new[3] + q_new[1] * q_new[2]), 1 - 2 * (q_new[2] ** 2 + q_new[3] ** 2)
                )
                q_new = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        s.a = np.array([(nvx - vx) / dt, (nvy - vy) / dt, (nvz - vz) / dt])
        s.p = np.array([px, py, pz])
        s.v = np.array([nvx, nvy, nvz])
        s.q = q_new
        s.w = np.array([nwx, nwy, nwz])
        s.on_ground = on_ground
