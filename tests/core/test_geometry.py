"""Geometry: conventions checked against independent constructions, plus property tests."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tagvio import geometry as g

unit = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1
)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def Rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def scipy_rotation() -> Any:
    """scipy's Rotation: the independent implementation the closed forms are checked against."""
    from scipy.spatial.transform import Rotation

    return Rotation


@given(unit)
def test_quat_to_rot_matches_scipy(q: list[float]) -> None:
    """Any (unnormalised) quaternion: the same matrix as scipy's, and a proper rotation."""
    qa = np.array(q)
    R = g.quat_to_rot(qa)
    assert np.allclose(R, scipy_rotation().from_quat(qa, scalar_first=True).as_matrix(), atol=1e-12)
    assert g.is_rotation(R)


half_turns = st.sampled_from([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0], [0, 1, -1, 1]])


@given(st.one_of(unit, half_turns.map(lambda v: [float(x) for x in v])), st.floats(0, 1e-7))
def test_rot_to_quat_matches_scipy_in_every_branch(q: list[float], eps: float) -> None:
    """Rotations near 180 deg (w ~ 0) take the x/y/z branches of Shepperd's method."""
    qa = np.array(q) + [eps, 0, 0, 0]
    R = scipy_rotation().from_quat(qa, scalar_first=True).as_matrix()
    got = g.rot_to_quat(R)
    ref = scipy_rotation().from_matrix(R).as_quat(scalar_first=True)
    assert got[0] >= 0
    assert g.quat_angle(got, ref) < 1e-7
    assert np.allclose(g.quat_to_rot(got), R, atol=1e-12)


@given(unit)
def test_rot_quat_round_trip_and_canonical_sign(q: list[float]) -> None:
    qa = g.quat_canonical(q)
    back = g.rot_to_quat(g.quat_to_rot(qa))
    assert back[0] >= 0
    assert np.allclose(back, qa, atol=1e-9) or (abs(qa[0]) < 1e-9 and np.allclose(back, -qa, atol=1e-9))


def test_quaternion_is_wxyz_scalar_first() -> None:
    """90 deg about z is [cos45, 0, 0, sin45] in [w, x, y, z] and maps x to y."""
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert np.allclose(g.quat_to_rot(q) @ [1, 0, 0], [0, 1, 0])


@given(unit, unit)
def test_quat_multiply_composes_rotations(a: list[float], b: list[float]) -> None:
    qa, qb = g.quat_canonical(a), g.quat_canonical(b)
    assert np.allclose(
        g.quat_to_rot(g.quat_multiply(qa, qb)), g.quat_to_rot(qa) @ g.quat_to_rot(qb), atol=1e-9
    )
    assert np.allclose(g.quat_to_rot(g.quat_conjugate(qa)), g.quat_to_rot(qa).T, atol=1e-9)


@given(unit, st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3))
def test_invert_and_chain(q: list[float], t: list[float]) -> None:
    T = g.transform_from_pq(t, g.quat_canonical(q))
    assert np.allclose(T @ g.invert(T), np.eye(4), atol=1e-9)
    p, qq = g.pq_from_transform(T)
    assert np.allclose(p, t)
    assert g.quat_angle(qq, q) < 1e-6
    pts = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0]])
    assert np.allclose(g.apply(T, pts), (T @ np.c_[pts, np.ones(2)].T).T[:, :3])


@given(angle, angle, angle)
def test_seed_camera_angles_are_rx_ry_rz_in_degrees(r: float, p: float, y: float) -> None:
    """R_CB = Rx(roll)·Ry(pitch)·Rz(yaw) composed from elementary matrices (ORIGINAL-CODE 5.2)."""
    R = g.rot_cam_body_seed(math.degrees(r), math.degrees(p), math.degrees(y))
    assert np.allclose(R, Rx(r) @ Ry(p) @ Rz(y), atol=1e-9)
    ref = scipy_rotation().from_euler("XYZ", [r, p, y]).as_matrix()  # intrinsic x-y'-z''
    assert np.allclose(R, ref, atol=1e-12)


def test_seed_qr01_and_hr01_axes() -> None:
    """QR01 yaw +90: body x = camera +y, body y = camera -x; HR01 yaw -90: body x = camera -y."""
    R = g.rot_cam_body_seed(0, 0, 90)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0]) and np.allclose(R @ [0, 1, 0], [-1, 0, 0])
    R = g.rot_cam_body_seed(0, 0, -90)
    assert np.allclose(R @ [1, 0, 0], [0, -1, 0]) and np.allclose(R @ [0, 1, 0], [1, 0, 0])
    # offset_camera_body [0, -0.105, 0] = the body origin seen from the camera: the camera sits 0.105 m ahead
    T_CB = g.transform_cam_body_seed(0, 0, 90, [0, -0.105, 0])
    camera_in_body = g.invert(T_CB)[:3, 3]
    assert np.allclose(camera_in_body, [0.105, 0, 0])


def test_ned_enu_against_compass_construction() -> None:
    """A point 1 m north, 2 m east, 3 m up is NED (1, 2, -3) and ENU (2, 1, 3)."""
    assert np.allclose(g.R_NED_ENU @ [2, 1, 3], [1, 2, -3])
    assert np.allclose(g.R_ENU_NED @ [1, 2, -3], [2, 1, 3])
    # a proper rotation (180 deg about the north-east diagonal), not a reflection
    assert g.is_rotation(g.R_NED_ENU)
    assert np.allclose(g.R_NED_ENU @ [1, 1, 0], [1, 1, 0])


def test_attitude_ned_frd_to_enu_flu_by_construction() -> None:
    """A vehicle facing east, level: yaw 90 deg in NED/FRD; in ENU/FLU it faces +x_enu: identity."""
    q_ned = g.rot_to_quat(Rz(math.pi / 2))
    q_enu = g.attitude_ned_frd_to_enu_flu(q_ned)
    assert g.quat_angle(q_enu, [1, 0, 0, 0]) < 1e-9
    # facing north, level: FRD->NED identity; in ENU/FLU the nose (x_flu) points to +y_enu
    R = g.quat_to_rot(g.attitude_ned_frd_to_enu_flu([1, 0, 0, 0]))
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0]) and np.allclose(R @ [0, 0, 1], [0, 0, 1])


@given(unit)
def test_attitude_conversions_are_inverse(q: list[float]) -> None:
    qa = g.quat_canonical(q)
    assert g.quat_angle(g.attitude_enu_flu_to_ned_frd(g.attitude_ned_frd_to_enu_flu(qa)), qa) < 1e-6


def test_frd_flu_flip() -> None:
    """FRD forward/right/down = FLU forward/-left/-up."""
    assert np.allclose(g.R_FLU_FRD @ [1, 2, 3], [1, -2, -3])


def test_opencv_camera_looking_down_at_z_down_floor() -> None:
    """Camera frame identity to the z-down map: optical axis (z) points into the floor, image x = map x."""
    T_WC = g.transform(np.eye(3), [1.0, 2.0, -1.5])
    floor_point_W = np.array([1.2, 2.0, 0.0])
    p_C = g.apply(g.invert(T_WC), floor_point_W)
    assert p_C[2] == pytest.approx(1.5) and p_C[0] == pytest.approx(0.2) and p_C[1] == pytest.approx(0.0)


small = st.lists(st.floats(-0.6, 0.6, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=50)
@given(unit, st.lists(small, min_size=1, max_size=8), st.data())
def test_markley_mean_ignores_sign_flips_and_is_weight_scale_invariant(
    base: list[float], spread, data
) -> None:
    """Samples within ~1 rad of a base rotation (a well-defined mean): flips and scale do not matter."""
    from scipy.spatial.transform import Rotation

    q0 = g.quat_canonical(base)
    Q = np.array([g.quat_multiply(q0, Rotation.from_rotvec(r).as_quat(scalar_first=True)) for r in spread])
    w = np.array(data.draw(st.lists(st.floats(0.1, 10), min_size=len(Q), max_size=len(Q))))
    flips = np.array(data.draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=len(Q), max_size=len(Q))))
    m1 = g.weighted_mean_quaternion(Q, w)
    m2 = g.weighted_mean_quaternion(Q * flips[:, None], 3.0 * w)
    assert g.quat_angle(m1, m2) < 1e-6


@given(unit, st.floats(0.0, 0.3))
def test_markley_mean_of_symmetric_pair_is_the_middle(q: list[float], a: float) -> None:
    """Rotations q·Rz(+a) and q·Rz(-a), equal weights: the mean is q (independent construction)."""
    q0 = g.quat_canonical(q)
    dz = lambda s: g.rot_to_quat(Rz(s))  # noqa: E731
    pair = np.array([g.quat_multiply(q0, dz(a)), -g.quat_multiply(q0, dz(-a))])
    assert g.quat_angle(g.weighted_mean_quaternion(pair, [1, 1]), q0) < 1e-6


@settings(max_examples=50)
@given(st.lists(unit, min_size=1, max_size=8), st.data())
def test_markley_mean_matches_scipy(qs: list[list[float]], data) -> None:
    """Any samples and weights (unnormalised, mixed signs): the same mean as scipy's Rotation.mean."""
    Q = np.array(qs)
    w = np.array(data.draw(st.lists(st.floats(0.1, 10), min_size=len(Q), max_size=len(Q))))
    ref = scipy_rotation().from_quat(Q, scalar_first=True).mean(weights=w).as_quat(scalar_first=True)
    M = (Q / np.linalg.norm(Q, axis=1)[:, None] * w[:, None]).T @ (Q / np.linalg.norm(Q, axis=1)[:, None])
    gap = np.diff(np.linalg.eigvalsh(M))[-1]  # the mean is defined when the top eigenvalue is simple
    if gap > 1e-6 * w.sum():
        assert g.quat_angle(g.weighted_mean_quaternion(Q, w), ref) < 1e-6


def test_markley_weights_pull_towards_heavier() -> None:
    a, b = np.array([1.0, 0, 0, 0]), g.rot_to_quat(Rz(0.4))
    m = g.weighted_mean_quaternion([a, b], [1, 3])
    assert g.quat_angle(m, b) < g.quat_angle(m, a)


def test_weighted_mean_position() -> None:
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]], dtype=float)
    assert np.allclose(g.weighted_mean_position(p, [1, 1, 2]), [0.25, 1.0, 0])
    with pytest.raises(ValueError, match="weights"):
        g.weighted_mean_position(p, [1, -1, 1])
    with pytest.raises(ValueError, match="3 samples"):
        g.weighted_mean_position(p, [1, 1])


def test_align_quaternion_signs() -> None:
    q = np.array([[1.0, 0, 0, 0], [-0.9, 0.1, 0, 0]])
    out = g.align_quaternion_signs(q, [1, 0, 0, 0])
    assert out[1, 0] > 0 and q[1, 0] < 0  # input untouched


def test_invalid_quaternion_raises() -> None:
    with pytest.raises(ValueError, match="not a valid quaternion"):
        g.quat_canonical([0, 0, 0, 0])
    with pytest.raises(ValueError, match="not a valid quaternion"):
        g.quat_canonical([float("nan"), 0, 0, 1])
    with pytest.raises(ValueError, match="not a valid quaternion"):
        g.quat_to_rot([0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite and non-zero"):
        g.weighted_mean_quaternion([[1, 0, 0, 0], [0, 0, 0, 0]])
    with pytest.raises(ValueError, match="N x 4"):
        g.weighted_mean_quaternion(np.zeros((0, 4)))


# --- batch forms, exp and skew: each against scipy's Rotation or numpy's cross product --------

rotvec = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3)


def _random_quats(n: int, seed: int) -> np.ndarray:
    """n quaternions [w, x, y, z] of random rotations (scipy), half of them with w < 0."""
    q = scipy_rotation().random(n, random_state=seed).as_quat(scalar_first=True)
    q[::2] *= -1.0
    return q


def test_quat_to_rot_batch_matches_scipy_and_the_scalar_form() -> None:
    """Random rotations, scaled by 0.5..2 (quat_to_rot_batch normalises; the unit form does not)."""
    q = _random_quats(200, seed=1)
    ref = scipy_rotation().from_quat(q, scalar_first=True).as_matrix()
    scale = np.linspace(0.5, 2.0, len(q))[:, None]
    assert np.allclose(g.quat_to_rot_batch(q * scale), ref, atol=1e-12)
    assert np.allclose(g.unit_quat_to_rot_batch(q), ref, atol=1e-12)
    assert np.allclose([g.unit_quat_to_rot(x) for x in q], ref, atol=1e-12)


def test_rot_to_quat_batch_matches_scipy_including_half_turns() -> None:
    """Random rotations plus rotations by pi - 1e-9 and pi about random axes (the x/y/z branches)."""
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rot = scipy_rotation()
    rots = rot.concatenate(
        [
            rot.random(200, random_state=3),
            rot.from_rotvec(axes * (np.pi - 1e-9)),
            rot.from_rotvec(axes * np.pi),
        ]
    )
    q = g.rot_to_quat_batch(rots.as_matrix())
    assert np.all(q[:, 0] >= 0.0)
    ref = rots.as_quat(scalar_first=True)
    assert np.all(np.minimum(np.abs(q - ref).max(axis=1), np.abs(q + ref).max(axis=1)) < 1e-9)
    scalar = np.array([g.rot_to_quat(R) for R in rots.as_matrix()])  # the scalar form agrees
    assert np.all(np.minimum(np.abs(q - scalar).max(axis=1), np.abs(q + scalar).max(axis=1)) < 1e-9)


def test_quat_multiply_batch_and_hamilton_tensor_compose_like_scipy() -> None:
    """a ⊗ b (batch, broadcast with one (4,), and through HAMILTON) = scipy's composition a * b."""
    a, b = _random_quats(100, seed=4), _random_quats(100, seed=5)
    rot = scipy_rotation()
    ref = (rot.from_quat(a, scalar_first=True) * rot.from_quat(b, scalar_first=True)).as_matrix()
    assert np.allclose(g.quat_to_rot_batch(g.quat_multiply_batch(a, b)), ref, atol=1e-12)
    one = (rot.from_quat(a[0], scalar_first=True) * rot.from_quat(b, scalar_first=True)).as_matrix()
    assert np.allclose(g.quat_to_rot_batch(g.quat_multiply_batch(a[0], b)), one, atol=1e-12)
    via_tensor = np.einsum("ijk,nj,nk->ni", g.HAMILTON, a, b)
    assert np.allclose(g.quat_to_rot_batch(via_tensor), ref, atol=1e-12)
    conj = a * g.QUAT_CONJUGATE_SIGNS
    assert np.allclose(g.quat_to_rot_batch(conj), rot.from_quat(a, scalar_first=True).inv().as_matrix())


@given(rotvec)
def test_exp_maps_match_scipy_rotvec(w: list[float]) -> None:
    """exp_so3 (cv2), exp_so3_batch (Rodrigues in numpy) and quat_exp = scipy's from_rotvec."""
    wa = np.array(w)
    ref = scipy_rotation().from_rotvec(wa)
    assert np.allclose(g.exp_so3(wa), ref.as_matrix(), atol=1e-12)
    assert np.allclose(g.exp_so3_batch(wa[None])[0], ref.as_matrix(), atol=1e-12)
    assert np.allclose(g.quat_to_rot(g.quat_exp(wa)), ref.as_matrix(), atol=1e-12)


def test_exp_maps_at_and_near_zero() -> None:
    """w = 0 gives the identity; w = 1e-13 the first-order rotation I + [w]x (quat_exp: [1, w/2])."""
    assert np.array_equal(g.exp_so3_batch(np.zeros((2, 3))), np.stack([np.eye(3)] * 2))
    assert np.allclose(g.exp_so3(np.zeros(3)), np.eye(3))
    tiny = np.array([1e-13, -2e-13, 3e-13])
    assert np.allclose(g.quat_exp(tiny), [1.0, *(tiny / 2)], atol=0, rtol=1e-12)
    assert np.allclose(g.exp_so3_batch(tiny[None])[0], np.eye(3) + g.skew(tiny), atol=1e-20)


@given(rotvec, rotvec)
def test_skew_is_the_cross_product(v: list[float], b: list[float]) -> None:
    """skew(v) @ b = v x b (numpy's cross), scalar and batch; skew(v) is antisymmetric."""
    va, ba = np.array(v), np.array(b)
    assert np.allclose(g.skew(va) @ ba, np.cross(va, ba), atol=1e-12)
    assert np.allclose(g.skew_batch(np.stack([va, ba]))[0] @ ba, np.cross(va, ba), atol=1e-12)
    assert np.array_equal(g.skew(va), -g.skew(va).T)


def test_angle_batches_match_scipy_magnitude() -> None:
    """quat_angle_batch, rotation_angle_batch and their scalar forms = |a^-1 b| (scipy), sign-safe."""
    a, b = _random_quats(100, seed=6), _random_quats(100, seed=7)
    rot = scipy_rotation()
    ra, rb = rot.from_quat(a, scalar_first=True), rot.from_quat(b, scalar_first=True)
    ref = (ra.inv() * rb).magnitude()
    assert np.allclose(g.quat_angle_batch(a, -b), ref, atol=1e-9)
    assert np.allclose([g.quat_angle(x, y) for x, y in zip(a, b, strict=True)], ref, atol=1e-9)
    assert np.allclose(g.rotation_angle_batch(ra.as_matrix(), rb.as_matrix()), ref, atol=1e-7)
    assert np.allclose(
        [g.rotation_angle(x, y) for x, y in zip(ra.as_matrix(), rb.as_matrix(), strict=True)], ref, atol=1e-7
    )
