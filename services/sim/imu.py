"""IMU model (thesis eq. 2): bias plus white Gaussian noise on gyro and accelerometer.

    w_m = w_B + b_g + r_g                       (2a)
    a_m = R^T (a_W - g e3) + b_a + r_a          (2b)   (z down: gravity is +g e3 in W)

The biases start at a random value (turn-on bias) and then random-walk. One sample per
IMU period is the mean of the true rates and accelerations over that period (an
integrating sensor), so the physics may run faster than the IMU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.sim.params import G
from services.sim.quat import F64


@dataclass(frozen=True)
class ImuNoise:
    """Noise model; sigmas are per sample at the IMU rate."""

    gyro_noise: float = 0.004  # rad/s, white
    accel_noise: float = 0.04  # m/s^2, white
    gyro_bias0: float = 0.003  # rad/s, turn-on bias sigma per axis
    accel_bias0: float = 0.05  # m/s^2
    gyro_bias_rw: float = 2e-5  # rad/s / sqrt(s)
    accel_bias_rw: float = 2e-4  # m/s^2 / sqrt(s)


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample: time since boot, the period it covers and the body-frame readings."""

    t_us: int
    dt: float
    gyro: F64
    accel: F64


class Imu:
    """Turns true motion into noisy, biased samples."""

    def __init__(self, noise: ImuNoise, rng: np.random.Generator) -> None:
        self.noise = noise
        self.rng = rng
        self.b_g = rng.normal(0.0, noise.gyro_bias0, 3)
        self.b_a = rng.normal(0.0, noise.accel_bias0, 3)

    def sample(self, t_us: int, dt: float, w_B: F64, a_W: F64, R: F64) -> ImuSample:
        """A sample from the period's mean body rate w_B and world acceleration a_W."""
        n = self.noise
        sq = math.sqrt(dt)
        self.b_g = self.b_g + self.rng.normal(0.0, n.gyro_bias_rw * sq, 3)
        self.b_a = self.b_a + self.rng.normal(0.0, n.accel_bias_rw * sq, 3)
        gyro = w_B + self.b_g + self.rng.normal(0.0, n.gyro_noise, 3)
        f = R.T @ (a_W - np.array([0.0, 0.0, G]))
        accel = f + self.b_a + self.rng.normal(0.0, n.accel_noise, 3)
        return ImuSample(t_us, dt, gyro, accel)
