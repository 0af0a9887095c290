"""PX4 SIH ground truth (MAVLink HIL_STATE_QUATERNION) as a tagvio Truth in the map frame.

SIH integrates its quadrotor in ECEF and publishes ``vehicle_global_position_groundtruth``
(lat/lon/alt) and ``vehicle_attitude_groundtruth`` (body FRD -> local NED); PX4's
HIL_STATE_QUATERNION stream sends lat/lon in 1e-7 deg (about 1.1 cm steps), alt in mm,
velocity in cm/s and the attitude as exact floats (streams/HIL_STATE_QUATERNION.hpp; its
time_usec is left 0, so the receiver stamps arrival time). We invert SIH's own projection
(PX4's MapProjection: azimuthal equidistant about SIH_LOC_LAT0/LON0, z = SIH_LOC_H0 - alt) to
SIH's local NED, then place that frame in the map: ``T_WN`` = yaw ``yaw0`` about z (down) and
the offset ``origin`` (where SIH's start point lies in the map, z included: the tag mat may sit
above SIH's ground, see apps/experiment/px4sitl.py). Pure; no MAVLink here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH (lib/geo)


@dataclass(frozen=True)
class SihFrame:
    """SIH's geodetic reference and where its local NED frame lies in the map."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw0_rad: float = 0.0

    def ned_from_lla(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """PX4's MapProjection.project (lib/geo/geo.cpp) and SIH's z = -(alt - H0)."""
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        lat0, lon0 = math.radians(self.lat0_deg), math.radians(self.lon0_deg)
        cos_d_lon = math.cos(lon - lon0)
        arg = max(-1.0, min(1.0, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon))
        c = math.acos(arg)
        k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
        x = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
        y = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
        return x, y, -(alt_m - self.alt0_m)

    def rotation(self) -> np.ndarray:
        """R_WN: SIH's NED axes in the map (a yaw about the shared down axis)."""
        c, s = math.cos(self.yaw0_rad), math.sin(self.yaw0_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_map(self, p_ned: Sequence[float]) -> np.ndarray:
        """A point of SIH's local NED in the map frame."""
        return self.rotation() @ np.asarray(p_ned, dtype=np.float64) + np.asarray(self.origin)

    def q_to_map(self, q_ned_wxyz: Sequence[float]) -> list[float]:
        """Body FRD -> NED attitude [w, x, y, z] as body FRD -> map (yaw0 prepended), w >= 0."""
        h = 0.5 * self.yaw0_rad
        a = (math.cos(h), 0.0, 0.0, math.sin(h))
        b = [float(x) for x in q_ned_wxyz]
        q = [
            a[0] * b[0] - a[3] * b[3],
            a[0] * b[1] - a[3] * b[2],
            a[0] * b[2] + a[3] * b[1],
            a[0] * b[3] + a[3] * b[0],
        ]
        n = math.sqrt(sum(x * x for x in q))
        sign = -1.0 if q[0] < 0 else 1.0
        return [sign * x / n for x in q]


def truth_fields(frame: SihFrame, hil: dict[str, float | list[float]]) -> dict[str, list[float]]:
    """p, q, v, w of a Truth message from a HIL_STATE_QUATERNION's fields (pymavlink to_dict())."""
    # PX4 casts lat * 1e7 to int32 (truncation toward zero): +0.5 step takes out the half-step
    # bias (5.6 mm north, 3.8 mm east at SIH's home); |lat|, |lon| > 0 assumed, true of any SIH home
    lat = (float(hil["lat"]) + math.copysign(0.5, float(hil["lat"]))) * 1e-7  # type: ignore[arg-type]
    lon = (float(hil["lon"]) + math.copysign(0.5, float(hil["lon"]))) * 1e-7  # type: ignore[arg-type]
    alt = float(hil["alt"]) * 1e-3  # type: ignore[arg-type]
    p = frame.to_map(frame.ned_from_lla(lat, lon, alt))
    v_ned = np.array([float(hil["vx"]), float(hil["vy"]), float(hil["vz"])]) * 0.01  # type: ignore[arg-type]
    v = frame.rotation() @ v_ned
    q = frame.q_to_map(hil["attitude_quaternion"])  # type: ignore[arg-type]
    w = [float(hil["rollspeed"]), float(hil["pitchspeed"]), float(hil["yawspeed"])]  # type: ignore[arg-type]
    return {"p": [float(x) for x in p], "q": q, "v": [float(x) for x in v], "w": w}
