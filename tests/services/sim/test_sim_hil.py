"""services/sim/hil.py: our vehicle as PX4's simulator_mavlink sees it (HIL_SENSOR, HIL_ACTUATOR_CONTROLS)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from services.sim.config import Config
from services.sim.hil import (
    MAG_NED_GAUSS,
    HilVehicle,
    hil_sensor_fields,
    motor_commands,
    pressure_hpa,
    px4_rotor_params,
)
from services.sim.imu import ImuSample
from services.sim.params import G, vehicle_params
from tagvio.px4params import load_params
from tagvio.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[3]


def _qr01():  # type: ignore[no-untyped-def]
    return vehicle_params(load_vehicle("qr01"))


def test_pressure_is_the_standard_atmosphere() -> None:
    """ISA: 1013.25 hPa at sea level, 898.76 hPa at 1000 m, 795.0 hPa at 2000 m (ICAO tables, to 0.1 hPa)."""
    assert pressure_hpa(0.0) == pytest.approx(1013.25)
    assert pressure_hpa(1000.0) == pytest.approx(898.76, abs=0.1)
    assert pressure_hpa(2000.0) == pytest.approx(795.0, abs=0.1)


def test_hil_sensor_fields_rotate_the_earth_field_and_carry_the_imu_sample() -> None:
    """Yawed 90 deg (body x = east), the body-frame field is (east, -north, down); the IMU sample passes as is.

    A touchdown spike beyond the full scale of PX4's int16 IMU FIFO (16 g, 2000 deg/s) saturates.
    Also: the fields pack into a HIL_SENSOR that pymavlink decodes to the same values (float32),
    with PX4's accel+gyro+mag+baro bits and id 0 (the lockstep IMU).
    """
    yaw = math.pi / 2
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    s = ImuSample(1_234_567, 0.004, np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.25, -G]))
    f = hil_sensor_fields(s, np.array([1.0, 2.0, -1.5]), R)
    n, e, d = MAG_NED_GAUSS
    assert (f["xmag"], f["ymag"], f["zmag"]) == pytest.approx((e, -n, d))
    assert (f["xgyro"], f["ygyro"], f["zgyro"]) == pytest.approx((0.1, -0.2, 0.3))
    assert (f["xacc"], f["yacc"], f["zacc"]) == pytest.approx((0.5, 0.25, -G))
    assert f["time_usec"] == 1_234_567 and f["id"] == 0
    assert f["pressure_alt"] == pytest.approx(488.0 + 1.5)
    assert f["fields_updated"] == 0b1101111111111
    spike = ImuSample(0, 0.004, np.array([40.0, 0.0, 0.0]), np.array([0.0, 0.0, -185.0]))
    f2 = hil_sensor_fields(spike, np.zeros(3), R)
    assert f2["zacc"] == pytest.approx(-16 * G) and f2["xgyro"] == pytest.approx(math.radians(2000))
    codec = mav.MAVLink(None, srcSystem=1, srcComponent=51)
    m = codec.parse_buffer(codec.hil_sensor_encode(**f).pack(codec))[0]
    assert m.get_type() == "HIL_SENSOR" and m.time_usec == 1_234_567
    assert m.zacc == pytest.approx(-G, rel=1e-6) and m.abs_pressure == pytest.approx(
        f["abs_pressure"], rel=1e-6
    )


def test_motor_commands_clamp_and_stop_when_disarmed() -> None:
    """Armed: PX4's outputs 0..3 are our rotors 1..4, clamped to [0, 1], NaN -> 0; disarmed: all zero."""
    controls = [0.3, 1.2, float("nan"), -0.1] + [0.9] * 12
    u, armed = motor_commands(controls, 128 | 1, 4)
    assert armed and u.tolist() == [0.3, 1.0, 0.0, 0.0]
    u, armed = motor_commands(controls, 1, 4)
    assert not armed and u.tolist() == [0.0] * 4
    with pytest.raises(ValueError, match="2 controls"):
        motor_commands([0.1, 0.2], 128, 4)


def test_px4_rotor_params_give_px4s_allocation_of_our_physics() -> None:
    """PX4's effectiveness of CA_ROTOR* (ActuatorEffectivenessRotors: thrust axis -z body, moment
    = CT (r x axis) - CT KM axis) equals our Multirotor's allocation (roll, pitch, yaw rows) per newton.

    And configs/px4/qr01-hil.params carries exactly these values (the file is generated from them).
    """
    from services.sim.dynamics import Multirotor

    vp = _qr01()
    p = {x.name: x.value for x in px4_rotor_params(vp)}
    n = int(p["CA_ROTOR_COUNT"])
    axis = np.array([0.0, 0.0, -1.0])
    moments = []
    for i in range(n):
        r = np.array([p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"], 0.0])
        ct, km = p[f"CA_ROTOR{i}_CT"], p[f"CA_ROTOR{i}_KM"]
        moments.append(ct * np.cross(r, axis) - ct * km * axis)
    eff = np.array(moments).T / p["CA_ROTOR0_CT"]  # 3 x n, per newton of rotor thrust
    ours = Multirotor(vp, np.zeros(3)).allocation[1:]
    np.testing.assert_allclose(eff, ours, atol=1e-4)
    assert p["CA_ROTOR0_CT"] == pytest.approx(vp.dynamics.motor_max_thrust_n, rel=1e-3)
    shipped = {x.name: x.value for x in load_params(REPO / "configs" / "px4" / "qr01-hil.params")}
    for name, value in p.items():
        assert shipped[name] == pytest.approx(value), name


def test_hil_vehicle_hovers_on_hover_thrust_and_rests_on_the_floor() -> None:
    """On the floor with motors off: specific force -g along body z, no motion, PX4's clock from t0.

    Then every rotor at the hover thrust fraction (m g / (n T_max)) for 2 s: the vehicle lifts
    off the floor's contact (it was pressed down) and hangs nearly still (rotor lag only),
    its accelerometer reading ~ -g.
    """
    vp = _qr01()
    v = HilVehicle(Config(vehicle="qr01", seed=3, start_position=(1.0, 1.0, 0.0)), vp, t0_us=5_000_000)
    z0 = float(v.body.state.p[2])
    s = v.step(np.zeros(4))
    assert s.t_us == 5_000_000 + 4000
    assert s.accel[2] == pytest.approx(-G, abs=0.3) and float(v.body.state.p[2]) == z0
    v.body.state.p[2] = z0 - 0.5  # in the air
    v.body.state.on_ground = False
    hover = np.full(4, vp.hover_thrust)
    v.body.omega[:] = math.sqrt(vp.hover_thrust) * vp.dynamics.motor_omega_max_rad_s
    for _ in range(500):
        s = v.step(hover)
    assert abs(float(v.body.state.p[2]) - (z0 - 0.5)) < 0.01
    assert np.linalg.norm(v.body.state.v) < 0.01
    assert s.accel[2] == pytest.approx(-G, abs=0.3)
