"""The simulator's models against independent constructions: rigid body, IMU, mixer,
attitude law, and the EKF's delayed-fusion horizon."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.control import AttitudeController, Mixer, body_z_to_attitude
from services.sim.dynamics import Multirotor
from services.sim.ekf import Ekf, EkfParams, VisionSample
from services.sim.imu import Imu, ImuNoise, ImuSample
from services.sim.params import G, vehicle_params
from services.sim.quat import q_from_euler
from tagvio.geometry import unit_quat_to_rot
from tagvio.vehicle import load_vehicle

PRESETS = ["qr01", "hr01"]


def _params(name: str):
    return vehicle_params(load_vehicle(name))


@pytest.mark.parametrize("name", PRESETS)
def test_presets_match_thesis_table_4(name: str) -> None:
    """Mass and size from table 4; frame type; hover thrust a plausible fraction of maximum."""
    p = _params(name)
    mass, size, n = {"qr01": (0.5, 0.250, 4), "hr01": (3.5, 0.695, 6)}[name]
    assert (p.mass_kg, p.size_m, p.dynamics.n_motors) == (mass, size, n)
    assert p.dynamics.arm_length_m == pytest.approx(size / 2)
    assert 0.2 < p.hover_thrust < 0.6


@pytest.mark.parametrize("name", PRESETS)
def test_hover_free_fall_and_torque(name: str) -> None:
    """1. Rotors at the hover command (after spin-up): acceleration ~ 0 (thrust = m g).
    2. Rotors off in the air: free fall at g (z down).
    3. Unequal rotor thrusts: angular acceleration = tau / J with tau = sum r_i x (0, 0, -T_i).
    """
    p = _params(name)
    body = Multirotor(p, np.array([0.0, 0.0, -5.0]))
    body.omega[:] = math.sqrt(p.hover_thrust) * p.dynamics.motor_omega_max_rad_s
    body.step(0.002, np.full(body.n, p.hover_thrust))
    assert np.allclose(body.state.a, 0.0, atol=1e-6)
    body = Multirotor(p, np.array([0.0, 0.0, -5.0]))
    body.step(0.002, np.zeros(body.n))
    assert body.state.a == pytest.approx([0.0, 0.0, G])
    body = Multirotor(p, np.array([0.0, 0.0, -5.0]))
    body.omega[:] = np.linspace(0.5, 0.9, body.n) * p.dynamics.motor_omega_max_rad_s
    T = body.thrusts()
    r, spin = p.dynamics.motor_layout()
    tau = sum(np.cross(r[i], [0.0, 0.0, -T[i]]) for i in range(body.n)) + np.array(
        [0.0, 0.0, float(spin @ T) * p.dynamics.torque_coeff_m]
    )
    w0 = body.state.w.copy()
    dt = 1e-4
    u = (body.omega / p.dynamics.motor_omega_max_rad_s) ** 2  # hold the speeds
    body.step(dt, u)
    assert (body.state.w - w0) / dt == pytest.approx(tau / np.array(p.dynamics.inertia_kgm2), rel=1e-3)


def test_motor_lag_is_first_order() -> None:
    """A step command reaches 63 % of its thrust-speed after one time constant."""
    p = _params("qr01")
    body = Multirotor(p, np.array([0.0, 0.0, -5.0]))
    tau = p.dynamics.motor_time_constant_s
    for _ in range(round(tau / 0.001)):
        body.step(0.001, np.ones(body.n))
    assert body.omega / p.dynamics.motor_omega_max_rad_s == pytest.approx(1 - math.exp(-1), abs=0.01)


def test_imu_model_eq2() -> None:
    """At rest and level: accel mean = (0, 0, -g) + b_a, gyro mean = b_g, spreads = the noise."""
    noise = ImuNoise(gyro_bias_rw=0.0, accel_bias_rw=0.0)
    imu = Imu(noise, np.random.default_rng(2))
    R = unit_quat_to_rot(q_from_euler(0.0, 0.0, 0.7))
    s = [imu.sample(k * 4000, 0.004, np.zeros(3), np.zeros(3), R) for k in range(20000)]
    acc = np.array([x.accel for x in s])
    gyr = np.array([x.gyro for x in s])
    assert acc.mean(axis=0) == pytest.approx(np.array([0.0, 0.0, -G]) + imu.b_a, abs=2e-3)
    assert gyr.mean(axis=0) == pytest.approx(imu.b_g, abs=2e-4)
    assert acc.std(axis=0) == pytest.approx(np.full(3, noise.accel_noise), rel=0.05)
    assert gyr.std(axis=0) == pytest.approx(np.full(3, noise.gyro_noise), rel=0.05)


@pytest.mark.parametrize("name", PRESETS)
def test_mixer_reproduces_unsaturated_wrench(name: str) -> None:
    """allocation @ rotor thrusts == requested (collective, torques) when nothing saturates."""
    p = _params(name)
    body = Multirotor(p, np.zeros(3))
    mixer = Mixer(p, body.allocation)
    torque = np.array([0.02, -0.015, 0.004]) * p.mass_kg
    u = mixer.mix(0.4, torque)
    wrench = body.allocation @ (u * p.dynamics.motor_max_thrust_n)
    assert not mixer.saturated
    assert wrench == pytest.approx(
        [0.4 * p.dynamics.n_motors * p.dynamics.motor_max_thrust_n, *torque], abs=1e-9
    )


def test_attitude_law() -> None:
    """Zero error -> zero rate; a pure roll error -> a roll rate of MC_ROLL_P x angle."""
    ctl = AttitudeController(_params("qr01"))
    q = q_from_euler(0.1, -0.2, 0.3)
    assert ctl.update(q, q) == pytest.approx(np.zeros(3), abs=1e-9)
    rate = ctl.update(np.array([1.0, 0, 0, 0]), q_from_euler(0.1, 0.0, 0.0))
    assert rate == pytest.approx([6.5 * 0.1, 0.0, 0.0], rel=1e-3, abs=1e-9)
    # body_z_to_attitude: the body z axis and heading come out as asked
    b3 = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    R = unit_quat_to_rot(body_z_to_attitude(b3, 0.4))
    assert R[:, 2] == pytest.approx(b3)
    assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(0.4, abs=0.05)


def _ekf_run(ev_delay_ms: float, stamp: str, latency_s: float = 0.1) -> float:
    """EKF on a 0.5 m, 0.3 Hz sine in x; vision arrives latency_s late, stamped at arrival
    or capture; returns the RMS position error against truth after the first 5 s."""
    ekf = Ekf(EkfParams(ev_delay_ms=ev_delay_ms, evp_noise=0.01))
    A, w = 0.5, 2 * math.pi * 0.3
    dt = 0.008
    queue: list[tuple[float, np.ndarray]] = []
    rng = np.random.default_rng(4)
    errs = []
    for k in range(int(12 / dt)):
        t = (k + 1) * dt
        a = np.array([-A * w * w * math.sin(w * t), 0.0, 0.0])
        f = a - np.array([0.0, 0.0, G])  # level attitude: body = world
        ekf.predict(ImuSample(round(t * 1e6), dt, np.zeros(3), f + rng.normal(0, 0.02, 3)))
        p_true = np.array([A * math.sin(w * t), 0.0, -1.0])
        if k % 4 == 0:  # 31 Hz camera
            queue.append((t, p_true + rng.normal(0, 0.005, 3)))
        while queue and queue[0][0] + latency_s <= t + 1e-9:
            t_cap, p_meas = queue.pop(0)
            t_us = round((t if stamp == "arrival" else t_cap) * 1e6)
            ekf.push_vision(VisionSample(t_us, p_meas, np.array([1.0, 0, 0, 0]), None, None, 100, 0))
        if t > 5:
            errs.append(np.linalg.norm(ekf.x.p - p_true))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_delayed_fusion_horizon() -> None:
    """Vision 100 ms late on a moving vehicle (peak speed 0.94 m/s):
    - stamped at arrival (timesync not converged) with EKF2_EV_DELAY = 100 ms, or stamped
      at capture (converged) with EV_DELAY = 0: fused at the right past time -> small error;
    - stamped at arrival with EV_DELAY = 0: fused as if current -> lags the motion.
    """
    compensated = _ekf_run(100.0, "arrival")
    synced = _ekf_run(0.0, "capture")
    naive = _ekf_run(0.0, "arrival")
    print(f"EKF rms error: EV_DELAY=100 ms {compensated * 100:.2f} cm, synced {synced * 100:.2f} cm, "
          f"uncompensated {naive * 100:.2f} cm")  # fmt: skip
    assert compensated < 0.01 and synced < 0.01
    assert naive > 3 * compensated


def test_position_controller_modes() -> None:
    """Acceleration-only axes get exactly the feed-forward; velocity setpoints drive the
    velocity error; the thrust vector points along (acc - g e3) and the collective is
    m |acc - g e3| / max thrust (mass model)."""
    from services.sim.control import PositionController, Setpoint

    p = _params("qr01")
    ctl = PositionController(p)
    nan3 = np.full(3, np.nan)
    acc = np.array([1.0, -0.5, -0.3])
    q_sp, thr = ctl.update(
        0.008, Setpoint(pos=nan3, vel=nan3, acc=acc), np.zeros(3), np.array([0.4, 0.2, 0.1]), 0.0
    )
    f = acc - np.array([0.0, 0.0, G])
    assert unit_quat_to_rot(q_sp)[:, 2] == pytest.approx(-f / np.linalg.norm(f))
    assert thr == pytest.approx(p.mass_kg * np.linalg.norm(f) / (4 * p.dynamics.motor_max_thrust_n))
    ctl.reset()
    _, thr_up = ctl.update(0.008, Setpoint(vel=np.array([0.0, 0.0, -0.5])), np.zeros(3), np.zeros(3), 0.0)
    assert thr_up > p.hover_thrust  # climbing (z down) needs more than hover thrust


def test_ekf_drops_out_of_order_and_too_old_samples() -> None:
    """A sample older than one already fused is dropped; one older than the 0.5 s horizon too."""
    q = np.array([1.0, 0, 0, 0])
    f = np.array([0.0, 0.0, -G])

    def rested() -> Ekf:
        ekf = Ekf(EkfParams())
        for k in range(1, 101):  # 0.8 s of IMU at rest
            ekf.predict(ImuSample(k * 8000, 0.008, np.zeros(3), f))
        return ekf

    ekf = rested()
    ekf.push_vision(VisionSample(700_000, np.zeros(3), q, None, None, 100, 0))
    ekf.predict(ImuSample(101 * 8000, 0.008, np.zeros(3), f))
    ekf.push_vision(VisionSample(690_000, np.ones(3), q, None, None, 100, 0))  # older than the last
    ekf.predict(ImuSample(102 * 8000, 0.008, np.zeros(3), f))
    assert (ekf.counters.ev_resets, ekf.counters.ev_out_of_order) == (1, 1)
    assert np.allclose(ekf.x.p, 0.0, atol=0.01)
    ekf = rested()
    ekf.push_vision(VisionSample(100_000, np.ones(3), q, None, None, 100, 0))  # 0.7 s old
    ekf.predict(ImuSample(101 * 8000, 0.008, np.zeros(3), f))
    assert (ekf.counters.ev_too_old, ekf.counters.ev_resets) == (1, 0)


@pytest.mark.parametrize(
    ("section", "match"),
    [
        ({"dynamics": {"bogus": 1}}, "dynamics: unknown key"),
        ({"dynamics": {"thrust_coeff": 1e-9}}, "hover thrust"),
    ],
)
def test_bad_vehicle_sections_name_the_file_and_key(section: dict, match: str) -> None:
    """Typos and implausible physics in a vehicle file are ConfigErrors naming the file."""
    from tagvio.errors import ConfigError
    from tagvio.vehicle import Vehicle

    v = Vehicle("x", 0.5, 0.25, np.eye(4), None, section, "configs/vehicles/x.yaml")
    with pytest.raises(ConfigError, match=f"x.yaml: .*{match}|x.yaml: {match}"):
        vehicle_params(v)


def test_truth_message_is_the_simulated_state_and_valid_on_the_wire() -> None:
    """1. an autopilot steps 0.5 s on a simulated clock; 2. truth_message of that instant.

    Result: a valid tagvio.Truth/1 (encode + decode through the schema) with the body's own
    state (p, q, v, w), the sim time and the autopilot's UNIX stamp.
    """
    from services.sim.autopilot import Autopilot, truth_message
    from services.sim.config import Config
    from tagvio import wire
    from tagvio.clock import SimClock

    ap = Autopilot(Config(), clock=SimClock())
    for _ in range(125):
        ap.step(0.004)
    msg = wire.decode(wire.encode(truth_message(ap, seq=7)))
    s = ap.body.state
    assert (msg["schema"], msg["seq"], msg["source"]) == ("tagvio.Truth/1", 7, "sim")
    assert msg["p"] == s.p.tolist() and msg["q"] == s.q.tolist()
    assert msg["v"] == s.v.tolist() and msg["w"] == s.w.tolist()
    assert msg["t_sim_ns"] == ap.t_sim_ns == 500_000_000 and msg["stamp_ns"] == ap.unix_ns()
    assert msg["armed"] is False
