"""The simulator's Euler-angle and small-vector helpers ([w, x, y, z], Hamilton, body -> world).

The rotation algebra itself (products, matrix <-> quaternion, exp, skew) is tagvio.geometry's,
closed forms in numpy. What stays here is what only the simulator needs: ZYX Euler angles
(PX4's attitude convention) and 3-vector arithmetic without numpy's per-call overhead (the
simulator calls these thousands of times per simulated second).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def yaw_of(q: F64) -> float:
    """Yaw (rotation about world z, ZYX Euler) of q, rad."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def euler_of(q: F64) -> tuple[float, float, float]:
    """(roll, pitch, yaw) ZYX Euler angles of q, rad."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return roll, pitch, yaw_of(q)


def q_from_yaw(yaw: float) -> F64:
    """Quaternion of a pure yaw rotation about z."""
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


def q_from_euler(roll: float, pitch: float, yaw: float) -> F64:
    """Quaternion of ZYX Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def cross(a: F64, b: F64) -> F64:
    """Cross product of two 3-vectors (np.cross costs ~30 us a call)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def norm3(v: F64) -> float:
    """Euclidean norm of a short vector."""
    return math.sqrt(float(v @ v))


def clip(x: F64, lo: F64 | float, hi: F64 | float) -> F64:
    """np.clip without its Python-level overhead (about 5x faster on short arrays)."""
    return np.minimum(np.maximum(x, lo), hi)
