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
Two calls go to OpenCV (imported inside them, so the simulator and the bridge never load
it): exp_so3 (cv2.Rodrigues) and markley_mean (cv2.eigen), the fastest forms for one 3-vector
and one 4x4. Each operation has one scalar form (plain floats, for the per-step loops) and,
where many are needed at once, one ``_batch`` form; the two agree to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


__all__ = [
    "HAMILTON",
    "QUAT_CONJUGATE_SIGNS",
    "R_ENU_NED",
    "R_FLU_FRD",
    "R_NED_ENU",
    "align_quaternion_signs",
    "apply",
    "attitude_enu_flu_to_ned_frd",
    "attitude_ned_frd_to_enu_flu",
    "exp_so3",
    "exp_so3_batch",
    "invert",
    "is_rotation",
    "markley_mean",
    "pq_from_transform",
    "quat_angle",
    "quat_angle_batch",
    "quat_canonical",
    "quat_conjugate",
    "quat_exp",
    "quat_multiply",
    "quat_multiply_batch",
    "quat_to_rot",
    "quat_to_rot_batch",
    "rot_cam_body_seed",
    "rot_to_quat",
    "rot_to_quat_batch",
    "rotation_angle",
    "rotation_angle_batch",
    "skew",
    "skew_batch",
    "transform",
    "transform_cam_body_seed",
    "transform_from_pq",
    "unit_quat_to_rot",
    "unit_quat_to_rot_batch",
    "weighted_mean_position",
    "weighted_mean_quaternion",
]


# --- quaternions -----------------------------------------------------------------------


def quat_canonical(q: ArrayLike) -> F64:
    """Return the unit quaternion [w, x, y, z] equal to ``q`` with ``w >= 0``.

    q and -q are the same rotation; one canonical sign makes results comparable.
    Raises ValueError for a zero or non-finite quaternion. Cheap enough for the
    simulator's inner loops (plain-float norm, no array validation beyond it).
    """
    qa = np.asarray(q, dtype=np.float64).reshape(4)
    n = math.sqrt(float(qa @ qa))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a valid quaternion: {qa.tolist()}")
    qa = qa / n
    return -qa if qa[0] < 0 else qa


def unit_quat_to_rot(q: ArrayLike) -> F64:
    """Rotation matrix (3x3) of a quaternion ``q = [w, x, y, z]`` taken to be of unit norm.

    The closed form, not normalised first: for the inner loops (simulator, bridge) whose
    quaternions are unit by construction. :func:`quat_to_rot` is the checked entry point.
    """
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def quat_to_rot(q: ArrayLike) -> F64:
    """Rotation matrix (3x3) of the quaternion ``q = [w, x, y, z]`` (normalised first).

    Raises ValueError for a zero or non-finite quaternion.
    """
    return unit_quat_to_rot(quat_canonical(q))


def _quat_rot_tensor() -> tuple[F64, F64]:
    """(C (16, 9), E (9,)) with R(q).flat = E + (q q^T).flat @ C for unit [w, x, y, z] q."""
    C = np.zeros((4, 4, 3, 3))
    w, x, y, z = 0, 1, 2, 3
    for (i, j), terms in {
        (0, 0): [(y, y, -2), (z, z, -2)],
        (0, 1): [(x, y, 2), (w, z, -2)],
        (0, 2): [(x, z, 2), (w, y, 2)],
        (1, 0): [(x, y, 2), (w, z, 2)],
        (1, 1): [(x, x, -2), (z, z, -2)],
        (1, 2): [(y, z, 2), (w, x, -2)],
        (2, 0): [(x, z, 2), (w, y, -2)],
        (2, 1): [(y, z, 2), (w, x, 2)],
        (2, 2): [(x, x, -2), (y, y, -2)],
    }.items():
        for a, b, c in terms:
            C[a, b, i, j] = c
    return C.reshape(16, 9), np.eye(3).reshape(9)


_QR_C, _QR_E = _quat_rot_tensor()


def unit_quat_to_rot_batch(q: F64) -> F64:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4) [w, x, y, z] (not normalised).

    R_ij = delta_ij + 2 * (products of components), e.g. R_00 = 1 - 2 (y^2 + z^2): all nine
    entries by one (N, 16) @ (16, 9) product of the outer products q q^T.
    """
    qq = (q[:, :, None] * q[:, None, :]).reshape(-1, 16)
    return (np.dot(qq, _QR_C) + _QR_E).reshape(-1, 3, 3)


def quat_to_rot_batch(q: F64) -> F64:
    """:func:`unit_quat_to_rot_batch` of quaternions (N, 4) normalised first."""
    return unit_quat_to_rot_batch(q / np.linalg.norm(q, axis=1, keepdims=True))


def rot_to_quat(R: ArrayLike) -> F64:
    """Quaternion [w, x, y, z] (w >= 0) of a rotation matrix.

    Shepperd's method (S. W. Shepperd, "Quaternion from rotation matrix", J. Guidance and
    Control 1(3), 1978): the largest of trace, R_00, R_11, R_22 picks which component to
    recover first (from a square root), so no branch divides by a number near zero. A
    matrix a little off orthonormal gives the quaternion of a nearby rotation (normalised).
    Plain floats (about twice as fast as numpy scalars: the simulator's attitude loop and
    the estimator call it per step). :func:`rot_to_quat_batch` is the vectorised form.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(R, dtype=np.float64).reshape(3, 3).tolist()
    tr = m00 + m11 + m22
    c = (tr, m00, m11, m22)
    k = c.index(max(c))  # the first maximum, as np.argmax
    if k == 0:
        s = math.sqrt(1.0 + tr) * 2.0
        q = [0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s]
    elif k == 1:
        s = math.sqrt(1.0 + 2.0 * m00 - tr) * 2.0
        q = [(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s]
    elif k == 2:
        s = math.sqrt(1.0 + 2.0 * m11 - tr) * 2.0
        q = [(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s]
    else:
        s = math.sqrt(1.0 + 2.0 * m22 - tr) * 2.0
        q = [(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s]
    return quat_canonical(q)


def rot_to_quat_batch(R: F64) -> F64:
    """Quaternions [w, x, y, z] (w >= 0) of rotation matrices (..., 3, 3), Shepperd's method.

    Picks, per matrix, the largest of 4w², 4x², 4y², 4z² to divide by (S. W. Shepperd,
    "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978), so it stays
    accurate near 180° (where the trace method loses the signs). Vectorised; agrees with
    :func:`rot_to_quat` per matrix to rounding (a few 1e-16).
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
    np.negative(q, out=q, where=q[..., :1] < 0.0)  # w >= 0 (q is ours: in place)
    return q


def quat_multiply(a: Sequence[float] | F64, b: Sequence[float] | F64) -> F64:
    """Hamilton product ``a ⊗ b`` of two [w, x, y, z] quaternions (rotation a after b).

    The components are unpacked as given (no array conversion: the simulator calls this
    thousands of times per simulated second); :func:`quat_multiply_batch` for many.
    """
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


def quat_multiply_batch(a: F64, b: F64) -> F64:
    """Hamilton products ``a ⊗ b`` of quaternions (..., 4), broadcast (either may be one (4,))."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _hamilton_tensor() -> F64:
    """G with (a ⊗ b)_i = sum_jk G_ijk a_j b_k for [w, x, y, z] quaternions."""
    e = np.eye(4)
    return quat_multiply_batch(e[:, None, :], e[None, :, :]).transpose(2, 0, 1).copy()


HAMILTON: Final[F64] = _hamilton_tensor()
"""The product as a (4, 4, 4) tensor: ``a ⊗ b = einsum("ijk,j,k->i", HAMILTON, a, b)``; for
products with a fixed factor as matrices (``q ⊗ v = (HAMILTON @ ... )``), many at once."""
QUAT_CONJUGATE_SIGNS: Final[F64] = np.array([1.0, -1.0, -1.0, -1.0])
"""``q * QUAT_CONJUGATE_SIGNS`` is the conjugate of q (any leading shape)."""


def quat_conjugate(q: ArrayLike) -> F64:
    """Conjugate (the inverse of a unit quaternion) of ``[w, x, y, z]``."""
    qa = np.asarray(q, dtype=np.float64)
    return np.array([qa[0], -qa[1], -qa[2], -qa[3]])


def quat_exp(rotvec: ArrayLike) -> F64:
    """Quaternion [w, x, y, z] of a rotation vector (axis * angle, rad); first order below 1e-12."""
    v = np.asarray(rotvec, dtype=np.float64)
    a = math.sqrt(float(v @ v))
    if a < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    s = math.sin(0.5 * a) / a
    return np.array([math.cos(0.5 * a), s * v[0], s * v[1], s * v[2]])


def quat_angle(a: ArrayLike, b: ArrayLike) -> float:
    """Angle in radians of the rotation between two quaternions, sign-safe (q ~ -q)."""
    a0, a1, a2, a3 = np.asarray(a, dtype=np.float64).tolist()  # plain floats: ~10x faster for one pair
    b0, b1, b2, b3 = np.asarray(b, dtype=np.float64).tolist()
    na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
    if na == 0.0 or nb == 0.0:
        return math.nan  # (as numpy's 0/0)
    d = abs((a0 / na) * (b0 / nb) + (a1 / na) * (b1 / nb) + (a2 / na) * (b2 / nb) + (a3 / na) * (b3 / nb))
    return 2.0 * math.acos(min(1.0, d))


def quat_angle_batch(a: F64, b: F64) -> F64:
    """:func:`quat_angle` of quaternion pairs (N, 4), (N, 4): angles (N,) in radians."""
    an = a / np.linalg.norm(a, axis=-1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=-1, keepdims=True)
    d = np.clip(np.abs(np.sum(an * bn, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(d)


def rotation_angle(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Angle in radians of ``R_a^T R_b`` (geodesic distance on SO(3))."""
    Ra = np.asarray(R_a, dtype=np.float64)
    Rb = np.asarray(R_b, dtype=np.float64)
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_angle_batch(R_a: F64, R_b: F64) -> F64:
    """:func:`rotation_angle` of rotation pairs (..., 3, 3), broadcast: angles (...,) in radians."""
    c = (np.einsum("...ji,...ji->...", R_a, R_b) - 1.0) / 2.0  # trace(R_a^T R_b)
    return np.arccos(np.clip(c, -1.0, 1.0))


def skew(v: Sequence[float] | F64) -> F64:
    """The 3x3 cross-product matrix [v]x of a 3-vector: ``skew(v) @ b = v x b``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def skew_batch(v: F64) -> F64:
    """:func:`skew` of vectors (N, 3): matrices (N, 3, 3)."""
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return K


def exp_so3(w: ArrayLike) -> F64:
    """Rotation matrix exp([w]x) of a rotation vector w (rad), by OpenCV's Rodrigues.

    cv2.Rodrigues costs about a microsecond a call, several times less than the closed form
    in numpy, and the least-squares solvers call it in their inner loop. OpenCV is imported
    here, not at the top: the simulator and the bridge import this module and never need it
    (importing cv2 costs ~0.25 s at each start).
    """
    import cv2

    R = np.asarray(cv2.Rodrigues(np.asarray(w, dtype=np.float64))[0], dtype=np.float64)
    return R


def exp_so3_batch(w: F64) -> F64:
    """exp([w]x) of rotation vectors (N, 3): matrices (N, 3, 3) (Rodrigues' formula).

    R = I + sin(th) [k]x + (1 - cos(th)) [k]x^2 with th = |w|, k = w / th (w = 0 gives I).
    """
    th: F64 = np.sqrt((w * w).sum(axis=1))
    Kx = skew_batch(w / np.where(th > 0.0, th, 1.0)[:, None])
    return np.eye(3) + np.sin(th)[:, None, None] * Kx + (1.0 - np.cos(th))[:, None, None] * (Kx @ Kx)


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


def markley_mean(Q: F64, w: F64) -> F64:
    """Markley's weighted mean of unit quaternions Q (N, 4) with weights w (N,) >= 0, unchecked.

    The eigenvector of the largest eigenvalue of sum(w_i q_i q_i^T) (Markley, Cheng,
    Crassidis, Oshman, "Averaging Quaternions", JGCD 2007; thesis eq. 16); q_i and -q_i
    contribute the same outer product, so input signs do not matter. Returned with w >= 0.
    One 4x4 symmetric eigen-decomposition by cv2.eigen (faster than numpy's on this size;
    the estimators call it per frame); :func:`weighted_mean_quaternion` checks its input.
    """
    import cv2  # here, not at the top: see exp_so3

    A = np.dot((Q * w[:, None]).T, Q)
    ok, _, V = cv2.eigen(A)  # symmetric: eigenvalues descending, eigenvectors as rows
    q = V[0] if ok else np.linalg.eigh(A)[1][:, -1]  # (cv2 fails only on non-finite input)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def weighted_mean_quaternion(q: ArrayLike, w: ArrayLike | None = None) -> F64:
    """:func:`markley_mean` of N x 4 [w, x, y, z] quaternions (any norm, any sign), checked.

    Raises ValueError for an empty or malformed set, zero or non-finite quaternions, or
    weights that are negative, non-finite or all zero.
    """
    qa = np.array(q, dtype=np.float64, ndmin=2)
    if qa.ndim != 2 or qa.shape[1] != 4 or len(qa) == 0:
        raise ValueError(f"expected N x 4 quaternions, got shape {qa.shape}")
    wa = np.ones(len(qa)) if w is None else _check_weights(w, len(qa))
    norms = np.linalg.norm(qa, axis=1)
    if not np.all(np.isfinite(norms)) or np.any(norms < 1e-12):
        raise ValueError("quaternions must be finite and non-zero")
    return markley_mean(qa / norms[:, None], wa)
