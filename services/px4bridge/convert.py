"""Pure conversions between tagvio messages and MAVLink ODOMETRY fields (no MAVLink import).

Frames: the map frame W is z-down (LOCAL_FRD, or NED when north-aligned); the body B is FRD.
MAVLink ODOMETRY (#331) wants q = body -> local [w, x, y, z] (tagvio's T_WB rotation as is),
and ``pose_covariance`` = the row-major upper triangle of the 6x6 covariance of
(x, y, z, roll, pitch, yaw): entries 0, 6, 11, 15, 18, 20 are the variances.

Rotation covariance. VisionPose.cov's rotation block is over small rotation vectors about
the MAP axes (left perturbation: R_true = exp([dtheta]x) R_est). MAVLink's is over the
ZYX Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll), PX4's convention). To first order
dtheta = E(roll, pitch, yaw) d(roll, pitch, yaw) with E's columns the world-frame axes of
each Euler rate: Rz Ry e_x, Rz e_y, e_z. So with J = E^-1, T = diag(I3, J):
cov_mavlink = T cov T^T (position-rotation cross terms included). The approximation is the
linearisation: exact for small errors, singular at pitch = +-90 deg (a multirotor never
flies there; beyond |pitch| > 85 deg the pose is refused as malformed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.geometry import unit_quat_to_rot

F64 = NDArray[np.float64]

UPPER_TRIANGLE = tuple((i, j) for i in range(6) for j in range(i, 6))
"""(row, col) of each of the 21 entries of MAVLink's pose_covariance, in order."""
VARIANCE_INDICES = (0, 6, 11, 15, 18, 20)
"""Where the diagonal (x, y, z, roll, pitch, yaw) sits in the 21 entries."""

_MAX_PITCH = math.radians(85.0)


class PoseRejectedError(ValueError):
    """A VisionPose that must not reach the autopilot; ``reason`` names the counter."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def euler_zyx(R: F64) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll), rad."""
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def euler_rate_jacobian(roll: float, pitch: float, yaw: float) -> F64:
    """J with d(roll, pitch, yaw) = J dtheta_world (first order), 3x3.

    E maps Euler rates to the world-frame rotation vector: columns Rz Ry e_x, Rz e_y, e_z.
    E's inverse is written out (det E = cos(pitch), which check_vision_pose keeps away from
    zero): numpy.linalg.inv cost ~20 of the ~155 us the bridge spends on a pose.
    """
    del roll  # E does not depend on roll for world-frame perturbations
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [sp * cy / cp, sp * sy / cp, 1.0]])


def pose_covariance_urt(cov36: Sequence[float], q_wxyz: Sequence[float]) -> list[float]:
    """MAVLink pose_covariance (21 floats) from VisionPose.cov (36 floats, map-axis rotations)."""
    C = np.asarray(cov36, dtype=np.float64).reshape(6, 6)
    roll, pitch, yaw = euler_zyx(unit_quat_to_rot(q_wxyz))
    T = np.eye(6)
    T[3:, 3:] = euler_rate_jacobian(roll, pitch, yaw)
    Ce = T @ C @ T.T
    return [float(Ce[i, j]) for i, j in UPPER_TRIANGLE]


def urt_to_matrix(urt: Sequence[float]) -> F64:
    """The symmetric 6x6 of a 21-entry upper triangle."""
    M = np.zeros((6, 6))
    for k, (i, j) in enumerate(UPPER_TRIANGLE):
        M[i, j] = M[j, i] = urt[k]
    return M


# MAVLink floats are float32: a finite double beyond its range does not pack (OverflowError);
# 1e30 leaves room for the Euler-covariance Jacobian (< 1e3 up to 85 deg pitch).
_MAX_ABS = 1e30


def _finite_list(v: Any, n: int) -> bool:
    return (
        isinstance(v, list | tuple)
        and len(v) == n
        and all(isinstance(x, int | float) and not isinstance(x, bool) and abs(x) <= _MAX_ABS for x in v)
    )


def check_vision_pose(msg: Any) -> tuple[list[float], list[float], list[float]]:
    """Validate a VisionPose for forwarding: returns (p, q normalised with w >= 0, cov36).

    Raises:
        PoseRejectedError: ``invalid`` (valid is false), ``failed`` (quality -1), ``malformed``
            (missing/NaN/inf pose fields, a non-unit quaternion, pitch beyond 85 deg),
            ``bad_cov`` (NaN/inf, asymmetric or negative-variance covariance).
    """
    if not isinstance(msg, dict) or msg.get("schema") != "tagvio.VisionPose/1":
        raise PoseRejectedError("malformed", "not a tagvio.VisionPose/1 message")
    if msg.get("valid") is not True:
        raise PoseRejectedError("invalid", "valid is false: the estimator has no pose for this frame")
    quality = msg.get("quality")
    if not isinstance(quality, int) or isinstance(quality, bool) or not -1 <= quality <= 100:
        raise PoseRejectedError("malformed", f"quality {quality!r} is not an integer in -1..100")
    if quality == -1:
        raise PoseRejectedError("failed", "quality -1 (estimator failed)")
    stamp = msg.get("stamp_ns")
    if not isinstance(stamp, int) or isinstance(stamp, bool) or stamp <= 0:
        raise PoseRejectedError("malformed", f"stamp_ns {stamp!r} is not a positive integer")
    p, q, cov = msg.get("p"), msg.get("q"), msg.get("cov")
    if not _finite_list(p, 3):
        raise PoseRejectedError("malformed", "p is not 3 finite numbers")
    if not _finite_list(q, 4):
        raise PoseRejectedError("malformed", "q is not 4 finite numbers")
    rc = msg.get("reset_counter", 0)
    if not isinstance(rc, int) or isinstance(rc, bool) or not 0 <= rc <= 255:
        raise PoseRejectedError("malformed", f"reset_counter {rc!r} is not in 0..255")
    qa = np.asarray(q, dtype=np.float64)
    norm = float(np.linalg.norm(qa))
    if abs(norm - 1.0) > 1e-2:
        raise PoseRejectedError("malformed", f"|q| = {norm:.4f} is not 1")
    qa = qa / norm
    if qa[0] < 0:
        qa = -qa
    if abs(euler_zyx(unit_quat_to_rot(qa))[1]) > _MAX_PITCH:
        raise PoseRejectedError("malformed", "pitch beyond 85 deg: Euler covariance undefined")
    if not _finite_list(cov, 36):
        raise PoseRejectedError("bad_cov", "cov is not 36 finite numbers (NaN covariance is refused)")
    C = np.asarray(cov, dtype=np.float64).reshape(6, 6)
    scale = float(np.max(np.abs(C))) if C.size else 0.0
    if np.max(np.abs(C - C.T)) > 1e-9 + 1e-6 * scale:
        raise PoseRejectedError("bad_cov", "cov is not symmetric")
    if np.min(np.diag(C)) < 0:
        raise PoseRejectedError("bad_cov", "cov has a negative variance")
    assert isinstance(p, list | tuple) and isinstance(cov, list | tuple)  # checked by _finite_list
    return [float(x) for x in p], [float(x) for x in qa], [float(x) for x in cov]


def body_velocity(v_map: Any, q_wxyz: Sequence[float]) -> list[float] | None:
    """VisionPose.v (map frame) rotated into the body FRD frame, or None if absent/not finite."""
    if not _finite_list(v_map, 3):
        return None
    R_WB = unit_quat_to_rot(q_wxyz)
    return [float(x) for x in R_WB.T @ np.asarray(v_map, dtype=np.float64)]


def map_velocity(v_body: Sequence[float], q_wxyz: Sequence[float]) -> list[float]:
    """A body-frame velocity rotated into the map frame (NaN stays NaN)."""
    v = np.asarray(v_body, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        return [math.nan] * 3
    return [float(x) for x in unit_quat_to_rot(q_wxyz) @ v]
