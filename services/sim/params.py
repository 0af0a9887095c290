"""Vehicle physics and controller parameters of the simulator.

They are read from a vehicle file's ``dynamics:`` and ``controller:`` sections
(configs/vehicles/qr01.yaml, hr01.yaml).

Mass and size come from the vehicle file's shared keys (thesis table 4); everything else is
documented next to the values in the YAML files. Missing sections fall back to the
defaults below (a 0.5 kg quadrotor); unknown keys are an error naming the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tagvio.config import coerce
from tagvio.errors import ConfigError
from tagvio.vehicle import Vehicle

G = 9.80665  # m/s^2, standard gravity


@dataclass(frozen=True)
class DynamicsParams:
    """Rigid body, rotors and drag of one multirotor (SI units)."""

    frame: Literal["quad_x", "hex_x"] = "quad_x"
    arm_length_m: float = 0.125
    inertia_kgm2: tuple[float, float, float] = (1.4e-3, 1.4e-3, 2.6e-3)
    thrust_coeff: float = 5.5e-7  # k_f: rotor thrust = k_f * omega^2, N/(rad/s)^2
    torque_coeff_m: float = 0.012  # k_m: rotor reaction torque = k_m * thrust, m
    motor_omega_max_rad_s: float = 2800.0
    motor_time_constant_s: float = 0.02  # first-order lag of rotor speed
    drag_linear_n_s_m: tuple[float, float, float] = (0.05, 0.05, 0.08)  # body axes
    drag_quadratic_n_s2_m2: float = 0.006
    drag_rotational_nm_s: float = 1e-4
    ground_clearance_m: float = 0.05  # body origin height above the floor when landed

    @property
    def n_motors(self) -> int:
        """4 for quad_x, 6 for hex_x."""
        return 4 if self.frame == "quad_x" else 6

    @property
    def motor_max_thrust_n(self) -> float:
        """Thrust of one rotor at full speed."""
        return self.thrust_coeff * self.motor_omega_max_rad_s**2

    def motor_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotor positions (n x 3, body FRD, m) and spin signs (+1: reaction torque +z body).

        quad_x: PX4 "Generic Quadrotor X" order (1 front-right CCW, 2 rear-left CCW,
        3 front-left CW, 4 rear-right CW); hex_x: 6 rotors every 60 deg from 30 deg,
        alternating spin.
        """
        L = self.arm_length_m
        if self.frame == "quad_x":
            angles = np.radians([45.0, 225.0, 315.0, 135.0])
            # a CCW rotor (seen from above) pushes the body CW: +z (down) yaw torque in FRD
            spins = np.array([1.0, 1.0, -1.0, -1.0])
        else:
            angles = np.radians([30.0, 90.0, 150.0, 210.0, 270.0, 330.0])
            spins = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
        pos = np.stack([L * np.cos(angles), L * np.sin(angles), np.zeros_like(angles)], axis=1)
        return pos, spins


@dataclass(frozen=True)
class ControllerParams:
    """Gains and limits of the PX4-like cascade (thesis 3.1.3). PX4 parameter in brackets."""

    pos_p_xy: float = 0.95  # [MPC_XY_P] 1/s
    pos_p_z: float = 1.0  # [MPC_Z_P] 1/s
    vel_max_xy: float = 2.0  # [MPC_XY_VEL_MAX] m/s
    vel_max_up: float = 1.0  # [MPC_Z_VEL_MAX_UP] m/s
    vel_max_down: float = 1.0  # [MPC_Z_VEL_MAX_DN] m/s
    vel_p_xy: float = 1.8  # [MPC_XY_VEL_P_ACC] (m/s^2)/(m/s)
    vel_i_xy: float = 0.4  # [MPC_XY_VEL_I_ACC]
    vel_d_xy: float = 0.2  # [MPC_XY_VEL_D_ACC]
    vel_p_z: float = 4.0  # [MPC_Z_VEL_P_ACC]
    vel_i_z: float = 2.0  # [MPC_Z_VEL_I_ACC]
    vel_d_z: float = 0.0  # [MPC_Z_VEL_D_ACC]
    vel_i_limit: float = 3.0  # integrator clamp, m/s^2
    acc_max_xy: float = 5.0  # m/s^2
    tilt_max_deg: float = 35.0  # [MPC_TILTMAX_AIR]
    thr_min: float = 0.08  # [MPC_THR_MIN] fraction of total max thrust
    thr_max: float = 0.95  # [MPC_THR_MAX]
    att_p: tuple[float, float, float] = (6.5, 6.5, 2.8)  # [MC_ROLL_P, MC_PITCH_P, MC_YAW_P] 1/s
    rate_max_deg_s: tuple[float, float] = (220.0, 200.0)  # [MC_ROLLRATE_MAX, MC_YAWRATE_MAX]
    rate_p: tuple[float, float, float] = (18.0, 18.0, 8.0)  # (rad/s^2)/(rad/s)
    rate_i: tuple[float, float, float] = (10.0, 10.0, 4.0)
    rate_d: tuple[float, float, float] = (0.25, 0.25, 0.0)
    rate_i_limit: float = 30.0  # rad/s^2 [MC_RR_INT_LIM, scaled]
    rate_d_cutoff_hz: float = 30.0  # [IMU_DGYRO_CUTOFF]
    land_speed: float = 0.7  # [MPC_LAND_SPEED] m/s
    descend_thrust_factor: float = 0.92  # descend without position: hover thrust x this


@dataclass(frozen=True)
class VehicleParams:
    """Everything the simulator needs about one vehicle."""

    name: str
    mass_kg: float
    size_m: float
    dynamics: DynamicsParams
    controller: ControllerParams

    @property
    def hover_thrust(self) -> float:
        """Collective thrust fraction that holds the vehicle in hover."""
        return self.mass_kg * G / (self.dynamics.n_motors * self.dynamics.motor_max_thrust_n)

    @property
    def mav_type(self) -> int:
        """MAV_TYPE_QUADROTOR (2) or MAV_TYPE_HEXAROTOR (13)."""
        return 2 if self.dynamics.n_motors == 4 else 13

    @property
    def inertia(self) -> np.ndarray:
        """Diagonal inertia matrix J (3x3)."""
        return np.diag(self.dynamics.inertia_kgm2)


def vehicle_params(vehicle: Vehicle) -> VehicleParams:
    """Parameters of a loaded vehicle; raises ConfigError naming the file and key."""
    where = vehicle.source
    dyn = coerce(vehicle.sections.get("dynamics", {}), DynamicsParams, f"{where}: dynamics")
    ctl = coerce(vehicle.sections.get("controller", {}), ControllerParams, f"{where}: controller")
    p = VehicleParams(vehicle.name, vehicle.mass_kg, vehicle.size_m, dyn, ctl)
    if not 0.1 < p.hover_thrust < 0.8 or not math.isfinite(p.hover_thrust):
        raise ConfigError(
            f"{where}: hover thrust {p.hover_thrust:.2f} of max is implausible "
            "(check mass_kg, thrust_coeff, motor_omega_max_rad_s)"
        )
    return p
