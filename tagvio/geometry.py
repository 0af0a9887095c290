"""Rigid transforms, quaternions and the frames of tagvio.

Conventions (DESIGN.md section 2):

- A transform ``T_AB`` is a 4x4 homogeneous matrix that maps coordinates expressed in
  frame B into frame A: ``p_A = T_AB @ p_B``. Chains read right to left:
  ``T_WB = T_WA @ T_AC @ T_CB``.
- Quaternions are ``[w, x, y, z]`` (scalar first, as PX4 and MAVLink) and Hamilton. The
  quaternion of ``T_AB`` rotates vectors from B to A. We return them with ``w >= 0``.
- Map frame W: right-handed, z down (into the floor). Body B: FRD. Camera C: OpenCV
  optical (x right, y down, z forward). Tag A: x right, y down (towards the tag's bottom
  row), z into the tag.

The conversions are closed forms in numpy, not scipy's ``Rotation``: importing
scipy.spatial costs ~0.3 s, paid at every service (re)start by whichever call came first
(the map load converts every tag's quaternion), and a single scipy conversion costs tens of
microseconds where the closed form costs a few. The tests check them against scipy.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


__all__ = [
    "R_ENU_NED",
    "R_FLU_FRD",
    "R_NED_ENU",
    "align_quaternion_signs",
    "apply",
    "attitude_enu_flu_to_ned_frd",
    "attitude_ned_frd_to_enu_flu",
    "invert",
    "is_rotation",
    "pq_from_transform",
    "quat_angle",
    "quat_canonical",
    "quat_conjugate",
    "quat_multiply",
    "quat_to_rot",
    "rot_cam_body_seed",
    "rot_to_quat",
    "rot_to_quat_batch",
    "rotation_angle",
    "transform",
    "transform_cam_body_seed",
    "transform_from_pq",
    "weighted_mean_position",
    "weighted_mean_quaternion",
]


# --- quaternions -----------------------------------------------------------------------


def quat_canonical(q: ArrayLike) -> F64:
    """Return the unit quaternion [w, x, y, z] equal to ``q`` with ``w >= 0``.

    q and -q are the same rotation; one canonical sign makes results comparable.
    Raises ValueError for a zero or non-finite quaternion.
    """
    qa = np.asarray(q, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(qa))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a valid quaternion: {qa.tolist()}")
    qa = qa / n
    return -qa if qa[0] < 0 else qa


def quat_to_rot(q: ArrayLike) -> F64:
    """Rotation matrix (3x3) of the quaternion ``q = [w, x, y, z]`` (normalised first).

    Raises ValueError for a zero or non-finite quaternion.
    """
    w, x, y, z = quat_canonical(q)
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: ArrayLike) -> F64:
    """Quaternion [w, x, y, z] (w >= 0) of a rotation matrix.

    Shepperd's method: of the four ways to recover q from R, use the one whose divisor
    (4w, 4x, 4y or 4z) is largest, so no branch divides by a number near zero. A matrix a
    little off orthonormal gives the quaternion of a nearby rotation (normalised).
    """
    m = np.asarray(R, dtype=np.float64).reshape(3, 3)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2], tr]))
    if i == 3:
        q = [1.0 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0] * 4
        q[0] = m[k, j] - m[j, k]
        q[1 + i] = 1.0 - tr + 2.0 * m[i, i]
        q[1 + j] = m[j, i] + m[i, j]
        q[1 + k] = m[k, i] + m[i, k]
    return quat_canonical(q)


def quat_multiply(a: ArrayLike, b: ArrayLike) -> F64:
    """Hamilton product ``a ⊗ b`` of two [w, x, y, z] quaternions (rotation a after b)."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: ArrayLike) -> F64:
    """Conjugate (the inverse of a unit quaternion) of ``[w, x, y, z]``."""
    qa = np.asarray(q, dtype=np.float64)
    return np.array([qa[0], -qa[1], -qa[2], -qa[3]])


def quat_angle(a: ArrayLike, b: ArrayLike) -> float:
    """Angle in radians of the rotation between two quaternions, sign-safe (q ~ -q)."""
    qa = np.asarray(a, dtype=np.float64)
    qb = np.asarray(b, dtype=np.float64)
    d = abs(float(np.dot(qa / np.linalg.norm(qa), qb / np.linalg.norm(qb))))
    return 2.0 * float(np.arccos(min(1.0, d)))


def rotation_angle(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Angle in radians of ``R_a^T R_b`` (geodesic distance on SO(3))."""
    Ra = np.asarray(R_a, dtype=np.float64)
    Rb = np.asarray(R_b, dtype=np.float64)
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def is_rotation(R: ArrayLike, tol: float = 1e-6) -> bool:
    """True when R is orthonormal with determinant +1 within ``tol``."""
    Ra = np.asarray(R, dtype=np.float64)
    return (
        Ra.shape == (3, 3)
        and bool(np.allclose(Ra.T @ Ra, np.eye(3), atol=tol))
        and abs(float(np.linalg.det(Ra)) - 1.0) < tol
    )


def align_quaternion_signs(q: ArrayLike, ref: ArrayLike) -> F64:
    """Flip each row of ``q`` (N x 4) into the hemisphere of ``ref``.

    Needed before any linear combination of quaternions (a FIR, a weighted sum): q and
    -q are the same rotation but cancel in a sum. The seed's FIR skipped this step.
    """
    qa = np.array(q, dtype=np.float64, ndmin=2)
    r = np.asarray(ref, dtype=np.float64)
    flip = qa @ r < 0.0
    qa[flip] *= -1.0
    return qa


# --- transforms ------------------------------------------------------------------------


def transform(R: ArrayLike, t: ArrayLike) -> F64:
    """4x4 homogeneous transform from rotation ``R`` (3x3) and translation ``t`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def transform_from_pq(p: ArrayLike, q: ArrayLike) -> F64:
    """T_AB from the position of B's origin in A and the quaternion [w, x, y, z] of B in A."""
    return transform(quat_to_rot(q), p)


def pq_from_transform(T: ArrayLike) -> tuple[F64, F64]:
    """Position (3,) and quaternion [w, x, y, z] (w >= 0) of a 4x4 transform T_AB."""
    Ta = np.asarray(T, dtype=np.float64)
    return Ta[:3, 3].copy(), rot_to_quat(Ta[:3, :3])


def invert(T: ArrayLike) -> F64:
    """Inverse of a rigid transform: T_BA from T_AB, without a general matrix inverse."""
    Ta = np.asarray(T, dtype=np.float64)
    R = Ta[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ Ta[:3, 3]
    return out


def apply(T: ArrayLike, points: ArrayLike) -> F64:
    """Map points (N x 3, or (3,)) from frame B to frame A with T_AB."""
    Ta = np.asarray(T, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    out = pts @ Ta[:3, :3].T + Ta[:3, 3]
    return out


# --- the seed's camera-to-body convention ------------------------------------------------


def rot_cam_body_seed(roll_deg: float, pitch_deg: float, yaw_deg: float) -> F64:
    """R_CB (body axes in camera coordinates) from the seed's ``roll_cam, pitch_cam, yaw_cam``.

    The original node composes tf2 ``setRPY`` of each elementary rotation as
    ``R_cam<-body = Rx(roll) · Ry(pitch) · Rz(yaw)`` with angles in degrees
    (ORIGINAL-CODE.md section 5.2). For QR01 (yaw +90) body x = camera +y.
    """
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(r), -math.sin(r)], [0.0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    return Rx @ Ry @ Rz


def transform_cam_body_seed(
    roll_deg: float, pitch_deg: float, yaw_deg: float, offset_camera_body: ArrayLike
) -> F64:
    """T_CB from the seed's angles and ``offset_camera_body`` (body origin in camera coordinates)."""
    return transform(rot_cam_body_seed(roll_deg, pitch_deg, yaw_deg), offset_camera_body)


# --- world/body frame families -----------------------------------------------------------

R_NED_ENU: Final[F64] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Maps ENU coordinates into NED: north = y_enu, east = x_enu, down = -z_enu."""
R_ENU_NED: Final[F64] = R_NED_ENU.T
R_FLU_FRD: Final[F64] = np.diag([1.0, -1.0, -1.0])
"""Maps FRD body coordinates into FLU (ROS body): 180 deg about x."""


def attitude_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> F64:
    """Convert an attitude q (FRD body -> NED) to ROS's q (FLU body -> ENU).

    R_ENU_FLU = R_ENU_NED · R_NED_FRD · R_FRD_FLU, as in PX4's frame_transforms.
    """
    R = R_ENU_NED @ quat_to_rot(q_ned_frd) @ R_FLU_FRD.T
    return rot_to_quat(R)


def attitude_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> F64:
    """Inverse of :func:`attitude_ned_frd_to_enu_flu`."""
    R = R_NED_ENU @ quat_to_rot(q_enu_flu) @ R_FLU_FRD
    return rot_to_quat(R)


# --- averages ----------------------------------------------------------------------------


def _check_weights(w: ArrayLike, n: int) -> F64:
    wa = np.asarray(w, dtype=np.float64).reshape(-1)
    if wa.shape[0] != n:
        raise ValueError(f"{wa.shape[0]} weights for {n} samples")
    if not np.all(np.isfinite(wa)) or np.any(wa < 0) or wa.sum() <= 0:
        raise ValueError("weights must be finite, non-negative and not all zero")
    return wa


def weighted_mean_position(p: ArrayLike, w: ArrayLike | None = None) -> F64:
    """Weighted mean sum(w_i p_i) / sum(w_i) of N x 3 positions (thesis eq. 12)."""
    pa = np.array(p, dtype=np.float64, ndmin=2)
    wa = np.ones(len(pa)) if w is None else _check_weights(w, len(pa))
    return (wa[:, None] * pa).sum(axis=0) / wa.sum()


def weighted_mean_quaternion(q: ArrayLike, w: ArrayLike | None = None) -> F64:
    """Markley's weighted quaternion mean of N x 4 [w, x, y, z] quaternions, sign-safe.

    The eigenvector of the largest eigenvalue of sum(w_i q_i q_i^T) (Markley, Cheng,
    Crassidis, Oshman, "Averaging Quaternions", JGCD 2007); q_i and -q_i contribute the
    same outer product, so input signs do not matter. Returned with w >= 0.
    """
    qa = np.array(q, dtype=np.float64, ndmin=2)
    if qa.ndim != 2 or qa.shape[1] != 4 or len(qa) == 0:
        raise ValueError(f"expected N x 4 quaternions, got shape {qa.shape}")
    wa = np.ones(len(qa)) if w is None else _check_weights(w, len(qa))
    norms = np.linalg.norm(qa, axis=1)
    if not np.all(np.isfinite(norms)) or np.any(norms < 1e-12):
        raise ValueError("quaternions must be finite and non-zero")
    qa = qa / norms[:, None]
    _, vecs = np.linalg.eigh((qa * wa[:, None]).T @ qa)  # eigenvalues ascending
    return quat_canonical(vecs[:, -1])


def rot_to_quat_batch(R: F64) -> F64:
    """Quaternions [w, x, y, z] (w >= 0) of rotation matrices (..., 3, 3), Shepperd's method.

    Picks, per matrix, the largest of 4w², 4x², 4y², 4z² to divide by (S. W. Shepperd,
    "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978), so it stays
    accurate near 180° (where the trace method loses the signs). Vectorised; equals
    :func:`rot_to_quat` per matrix.
    """
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    C = np.empty((*R.shape[:-2], 4, 4))  # row k = 4 q_k q
    C[..., 0, 0] = 1.0 + m00 + m11 + m22
    C[..., 1, 1] = 1.0 + m00 - m11 - m22
    C[..., 2, 2] = 1.0 - m00 + m11 - m22
    C[..., 3, 3] = 1.0 - m00 - m11 + m22
    C[..., 0, 1] = C[..., 1, 0] = R[..., 2, 1] - R[..., 1, 2]
    C[..., 0, 2] = C[..., 2, 0] = R[..., 0, 2] - R[..., 2, 0]
    C[..., 0, 3] = C[..., 3, 0] = R[..., 1, 0] - R[..., 0, 1]
    C[..., 1, 2] = C[..., 2, 1] = R[..., 1, 0] + R[..., 0, 1]
    C[..., 1, 3] = C[..., 3, 1] = R[..., 0, 2] + R[..., 2, 0]
    C[..., 2, 3] = C[..., 3, 2] = R[..., 2, 1] + R[..., 1, 2]
    shape = R.shape[:-2]
    Cf = C.reshape(-1, 4, 4)
    rows = np.arange(Cf.shape[0])
    k = np.argmax(np.diagonal(Cf, axis1=1, axis2=2), axis=1)
    q = Cf[rows, k] * (0.5 / np.sqrt(Cf[rows, k, k]))[:, None]
    q = q.reshape(*shape, 4)
    return q * np.where(q[..., :1] < 0.0, -1.0, 1.0)
