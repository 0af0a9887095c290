"""Small, fast quaternion helpers for the inner loops ([w, x, y, z], Hamilton, body -> world).

tagvio.geometry does the same through scipy, which costs tens of microseconds a call; the
simulator calls these thousands of times per simulated second, so they are written out.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def qmul(a: F64, b: F64) -> F64:
    """Hamilton product a ⊗ b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def qconj(q: F64) -> F64:
    """Conjugate (inverse of a unit quaternion)."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def qnorm(q: F64) -> F64:
    """Unit quaternion with w >= 0."""
    n = math.sqrt(float(q @ q))
    out = q / n
    return -out if out[0] < 0 else out


def qrot(q: F64) -> F64:
    """Rotation matrix R (3x3) of q: v_world = R @ v_body."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def qexp(rotvec: F64) -> F64:
    """Quaternion of a rotation vector (axis * angle)."""
    a = math.sqrt(float(rotvec @ rotvec))
    if a < 1e-12:
        return np.array([1.0, 0.5 * rotvec[0], 0.5 * rotvec[1], 0.5 * rotvec[2]])
    s = math.sin(0.5 * a) / a
    return np.array([math.cos(0.5 * a), s * rotvec[0], s * rotvec[1], s * rotvec[2]])


def qlog(q: F64) -> F64:
    """Rotation vector of a unit quaternion (shortest rotation)."""
    if q[0] < 0:
        q = -q
    v = q[1:]
    s = math.sqrt(float(v @ v))
    if s < 1e-12:
        return 2.0 * v
    return (2.0 * math.atan2(s, q[0]) / s) * v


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


def skew(v: F64) -> F64:
    """The 3x3 cross-product matrix of v ([v]x times b is v cross b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def rot_to_q_fast(R: F64) -> F64:
    """Quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    return qnorm(q)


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
