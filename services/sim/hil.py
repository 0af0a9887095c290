"""Our vehicle as PX4's simulator_mavlink sees it (HIL): HIL_SENSOR out, HIL_ACTUATOR_CONTROLS in. Pure.

PX4 v1.17's simulator_mavlink (src/modules/simulation/simulator_mavlink, airframe 10016
``none_iris`` style) is PX4's side of Gazebo-classic and jMAVSim: PX4 connects as a TCP
client to the simulator on port 4560, and then

- every HIL_SENSOR with ``id`` 0 sets PX4's clock to its ``time_usec`` (lockstep: PX4's time
  is the simulator's, ``px4_clock_settime``) and publishes the fields its ``fields_updated``
  bits name: accel (bits 0-2, m/s^2, body FRD, specific force), gyro (3-5, rad/s), mag (6-8,
  gauss), baro (9 abs_pressure hPa, 11 pressure_alt, 12 temperature);
- after each control cycle PX4 answers HIL_ACTUATOR_CONTROLS: ``controls[i]`` is output
  PWM_MAIN_FUNC<i+1> (Motor1..4 = 101..104), a non-reversible motor scaled to [0, 1]
  (pwm_out_sim), all zero while disarmed; ``mode`` has bit 128 when armed; ``flags`` bit 0
  says PX4 runs lockstep. The simulator must wait for that answer before the next step.

This module is the pure part: :class:`HilVehicle` (our rigid body and IMU model, stepped one
IMU period per call, with the motor commands PX4 sent), :func:`hil_sensor_fields` (a
sample + the vehicle's pose -> HIL_SENSOR fields), :func:`motor_commands` (HIL_ACTUATOR_CONTROLS
-> our rotor commands) and :func:`px4_rotor_params` (our rotor geometry as PX4's CA_ROTOR*
parameters, so PX4's control allocation matches the physics it drives). The socket and the
lockstep loop are apps/experiment/px4hil.py.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.sim.config import Config
from services.sim.dynamics import Multirotor
from services.sim.imu import Imu, ImuSample
from services.sim.params import VehicleParams
from services.sim.quat import F64
from tagvio.geometry import unit_quat_to_rot
from tagvio.px4params import Param

# HIL_SENSOR fields_updated bits (SimulatorMavlink.hpp SensorSource)
ACCEL_BITS = 0b111
GYRO_BITS = 0b111000
MAG_BITS = 0b111000000
BARO_BITS = 0b1101000000000
MODE_FLAG_ARMED = 128
# Earth's field where PX4 SITL's default home is (Zurich: ~0.21 G north, 0.016 G east, 0.43 G
# down). EKF2_MAG_TYPE 5 makes EKF2 ignore it; it is sent so PX4's sensor checks see a magnetometer.
MAG_NED_GAUSS = (0.21, 0.016, 0.43)
# PX4's simulated IMU is a FIFO of int16 counts: accel 16 g, gyro 2000 deg/s full scale
# (SimulatorMavlink.cpp update_sensors). A reading beyond it would overflow PX4's int16
# conversion (a touchdown on our rigid floor at 0.7 m/s is a 175 m/s^2 spike in one 4 ms sample),
# so it saturates here as a real sensor's does.
ACCEL_RANGE = 16.0 * 9.80665
GYRO_RANGE = math.radians(2000.0)
SEA_LEVEL_HPA = 1013.25
HOME_ALT_M = 488.0  # PX4's default home altitude; only the barometer uses it


def pressure_hpa(alt_m: float) -> float:
    """ISA static pressure (hPa) at ``alt_m`` above mean sea level (troposphere)."""
    return SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


def hil_sensor_fields(
    s: ImuSample, p_W: F64, R_WB: F64, *, rng: np.random.Generator | None = None
) -> dict[str, Any]:
    """HIL_SENSOR fields of one IMU sample at the vehicle's pose (map frame W taken as NED).

    Accelerometer and gyro are the sample's (the IMU model's noise and bias), saturated at the
    full scale of PX4's simulated IMU (ACCEL_RANGE, GYRO_RANGE); the magnetometer
    is the earth field in body axes and the barometer the ISA pressure at HOME_ALT_M - z, each
    with a little white noise when ``rng`` is given (1 mG, 0.01 hPa).
    """
    acc = np.clip(s.accel, -ACCEL_RANGE, ACCEL_RANGE)
    gyr = np.clip(s.gyro, -GYRO_RANGE, GYRO_RANGE)
    m = R_WB.T @ np.asarray(MAG_NED_GAUSS)
    alt = HOME_ALT_M - float(p_W[2])
    press = pressure_hpa(alt)
    if rng is not None:
        m = m + rng.normal(0.0, 1e-3, 3)
        press += float(rng.normal(0.0, 0.01))
    return {
        "time_usec": int(s.t_us),
        "xacc": float(acc[0]),
        "yacc": float(acc[1]),
        "zacc": float(acc[2]),
        "xgyro": float(gyr[0]),
        "ygyro": float(gyr[1]),
        "zgyro": float(gyr[2]),
        "xmag": float(m[0]),
        "ymag": float(m[1]),
        "zmag": float(m[2]),
        "abs_pressure": press,
        "diff_pressure": 0.0,
        "pressure_alt": alt,
        "temperature": 20.0,
        "fields_updated": ACCEL_BITS | GYRO_BITS | MAG_BITS | BARO_BITS,
        "id": 0,
    }


def motor_commands(controls: Sequence[float], mode: int, n_motors: int) -> tuple[F64, bool]:
    """(rotor commands in [0, 1], armed) from HIL_ACTUATOR_CONTROLS ``controls`` and ``mode``.

    PX4's output i is Motor i+1 (PWM_MAIN_FUNCi = 100 + i); our rotor i is PX4's Motor i+1
    (the quad_x order of services/sim/params.py is PX4's). Non-finite values and values
    outside [0, 1] are clamped; disarmed, every rotor stops.
    """
    armed = bool(int(mode) & MODE_FLAG_ARMED)
    u = np.array([float(c) for c in controls[:n_motors]], dtype=np.float64)
    if len(u) < n_motors:
        raise ValueError(f"HIL_ACTUATOR_CONTROLS has {len(u)} controls, the vehicle {n_motors} rotors")
    u = np.where(np.isfinite(u), np.clip(u, 0.0, 1.0), 0.0)
    return (u if armed else np.zeros(n_motors)), armed


def px4_rotor_params(vp: VehicleParams) -> list[Param]:
    """PX4's CA_ROTOR* parameters (control allocation geometry) of our vehicle's rotors.

    CA_ROTORi_PX/PY: rotor position in body FRD (m); CA_ROTORi_KM: reaction torque per thrust
    (m), positive for a counter-clockwise rotor (seen from above), which is our spin +1;
    CA_ROTORi_CT: thrust at full command (N): PX4 normalises the allocation, so only the
    ratios matter, but the values are the physics'.
    """
    d = vp.dynamics
    r, spin = d.motor_layout()
    out = [Param("CA_AIRFRAME", 0, 6), Param("CA_ROTOR_COUNT", d.n_motors, 6)]
    for i in range(d.n_motors):
        out += [
            Param(f"CA_ROTOR{i}_PX", round(float(r[i, 0]), 4), 9),
            Param(f"CA_ROTOR{i}_PY", round(float(r[i, 1]), 4), 9),
            Param(f"CA_ROTOR{i}_KM", round(float(spin[i] * d.torque_coeff_m), 4), 9),
            Param(f"CA_ROTOR{i}_CT", round(d.motor_max_thrust_n, 3), 9),
        ]
    return out


@dataclass
class _Accum:
    w: F64
    a: F64
    n: int = 0


class HilVehicle:
    """Our rigid body (services/sim/dynamics.py) and IMU model (imu.py), without our autopilot.

    ``step(motor_cmd)`` runs the physics for one IMU period (physics_hz / imu_hz sub-steps)
    with the rotor commands PX4 sent and returns the IMU sample at the period's end, as the
    integrating sensor of imu.py sees it. Time starts at ``t0_us`` (PX4's clock: PX4 treats a
    zero timestamp as invalid, so the simulation does not start at 0).
    """

    def __init__(self, cfg: Config, vp: VehicleParams, *, t0_us: int = 1_000_000) -> None:
        self.cfg = cfg
        self.vp = vp
        rng = np.random.default_rng(cfg.seed)
        self.body = Multirotor(vp, np.array(cfg.start_position, dtype=float), math.radians(cfg.start_yaw_deg))
        self.imu = Imu(cfg.imu, rng)
        self.sensor_rng = np.random.default_rng([cfg.seed, 0x411])
        self.sub_steps = round(cfg.physics_hz / cfg.imu_hz)
        self.dt_phys_ns = round(1e9 / cfg.physics_hz)
        self.t0_us = t0_us
        self.t_sim_ns = 0

    @property
    def dt_imu(self) -> float:
        """One IMU period, s."""
        return self.sub_steps * self.dt_phys_ns / 1e9

    def time_us(self) -> int:
        """The simulation's (= PX4's) clock, us."""
        return self.t0_us + self.t_sim_ns // 1000

    def step(self, motor_cmd: F64) -> ImuSample:
        """One IMU period of physics with ``motor_cmd``; the IMU sample at its end."""
        acc = _Accum(np.zeros(3), np.zeros(3))
        dt = self.dt_phys_ns / 1e9
        for _ in range(self.sub_steps):
            self.body.step(dt, motor_cmd)
            acc.w += self.body.state.w
            acc.a += self.body.state.a
            acc.n += 1
            self.t_sim_ns += self.dt_phys_ns
        s = self.body.state
        return self.imu.sample(
            self.time_us(), self.dt_imu, acc.w / acc.n, acc.a / acc.n, unit_quat_to_rot(s.q)
        )

    def sensor_fields(self, s: ImuSample) -> dict[str, Any]:
        """HIL_SENSOR fields of sample ``s`` at the vehicle's current pose."""
        st = self.body.state
        return hil_sensor_fields(s, st.p, unit_quat_to_rot(st.q), rng=self.sensor_rng)
