"""tagvio.px4truth: SIH's HIL_STATE_QUATERNION to the map frame, against independent constructions."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from tagvio.px4truth import EARTH_RADIUS_M, SihFrame, truth_fields

LAT0, LON0, ALT0 = 47.397742, 8.545594, 489.4


def _lla(north: float, east: float, down: float) -> tuple[float, float, float]:
    """Flat-earth inverse of a small NED offset (independent of PX4's azimuthal projection)."""
    lat = LAT0 + math.degrees(north / EARTH_RADIUS_M)
    lon = LON0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(LAT0))))
    return lat, lon, ALT0 - down


def test_projection_matches_flat_earth_over_metres() -> None:
    """Within 5 m of home PX4's projection and the flat-earth formula agree to 0.01 mm."""
    fr = SihFrame(LAT0, LON0, ALT0)
    for n, e, d in [(0.0, 0.0, 0.0), (3.0, -2.0, -0.8), (-4.5, 4.0, 0.1)]:
        got = fr.ned_from_lla(*_lla(n, e, d))
        assert np.allclose(got, (n, e, d), atol=1e-5)


def test_truth_in_the_map_frame() -> None:
    """NED (1, 2, -0.5) with the map turned -90 deg and shifted: position, velocity, attitude.

    Steps: build the lat/lon/alt of a known NED point and a known body attitude (yaw 30 deg,
    pitch 5 deg in NED), quantise them as PX4 does (1e-7 deg, mm, cm/s, int truncation), convert.
    Result: p and v are R_z(-90 deg) of NED plus the origin, within the quantisation (1.1 cm in
    lat, 0.75 cm in lon, half a step after the bias correction); q is R_z(-90 deg) * q_NED.
    """
    yaw0 = -math.pi / 2
    fr = SihFrame(LAT0, LON0, ALT0, origin=(2.45, 1.675, -0.25), yaw0_rad=yaw0)
    lat, lon, alt = _lla(1.0, 2.0, -0.5)
    r_ned = Rotation.from_euler("ZYX", [30, 5, 0], degrees=True)
    x, y, z, w = r_ned.as_quat()
    hil = {
        "lat": int(lat * 1e7),
        "lon": int(lon * 1e7),
        "alt": int(alt * 1e3),
        "vx": 30,
        "vy": -10,
        "vz": 5,
        "attitude_quaternion": [-w, -x, -y, -z],  # the same rotation, w < 0 (as SIH sends it)
        "rollspeed": 0.1,
        "pitchspeed": 0.0,
        "yawspeed": 0.0,
    }
    out = truth_fields(fr, hil)
    Rz = Rotation.from_euler("z", yaw0)
    p_expect = Rz.apply([1.0, 2.0, -0.5]) + np.array([2.45, 1.675, -0.25])
    assert np.allclose(out["p"], p_expect, atol=0.006)
    assert np.allclose(out["v"], Rz.apply([0.30, -0.10, 0.05]), atol=1e-9)
    q = out["q"]
    assert q[0] >= 0
    q_expect = (Rz * r_ned).as_quat()
    dot = abs(np.dot([q[1], q[2], q[3], q[0]], q_expect))
    assert dot > 1 - 1e-9
    assert out["w"] == [0.1, 0.0, 0.0]
