"""The compiled estimator front end (tagvio.obs_kernel) against independent constructions.

- ``gather``: against the message read field by field in plain Python (ids ascending,
  unknown ids skipped, missing parts filled), and its errors on malformed tags.
- ``body_poses``: rotations against scipy's Rotation, T_WB against numpy's inverse and
  products, q_WB against scipy's quaternion of that T_WB's rotation.
- ``raw_metric_plumb_bob``: the same doubles as forward differences of
  CameraModel.distort_normalized, and near the central differences of cv2.projectPoints.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tagvio.camera_model import CameraModel
from tagvio.geometry import HAMILTON, QUAT_CONJUGATE_SIGNS
from tagvio.obs_kernel import body_poses, gather, raw_metric_plumb_bob


def _pose(rng: np.random.Generator, err: float) -> dict:
    q = rng.normal(size=4) * rng.uniform(0.5, 2.0)  # not unit: the kernel normalises
    return {"p": rng.normal(size=3).tolist(), "q": q.tolist(), "reproj_err_px": err}


def _tag(rng: np.random.Generator, tid: int) -> dict:
    return {
        "id": tid,
        "poses": [_pose(rng, 0.3), _pose(rng, 0.9)],
        "corners_undist_px": rng.uniform(0, 700, (4, 2)).tolist(),
        "size_m": 0.128,
        "ambiguity_ratio": 0.33,
    }


def _expected_row(t: dict) -> list[float]:
    """The 24 floats of a tag read independently: 2 x (p, q, err), then the corners."""
    out: list[float] = []
    poses = t.get("poses") or []
    for j in range(2):
        if j < len(poses):
            out += [*poses[j]["p"], *poses[j]["q"], poses[j]["reproj_err_px"]]
        else:
            out += [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, np.inf]
    c = t.get("corners_undist_px")
    out += [v for uv in c for v in uv] if c is not None else [np.nan] * 8
    return out


def test_gather_reads_map_tags_in_id_order_and_fills_missing_parts():
    rng = np.random.default_rng(3)
    tags = [_tag(rng, tid) for tid in (40, 7, 999, 12, 7, 2**70)]  # 999, 2**70 not in the map; 7 twice
    del tags[3]["poses"][1]  # one solution only
    del tags[1]["corners_undist_px"]
    del tags[1]["size_m"]
    del tags[3]["ambiguity_ratio"]
    row_of = {7: 5, 12: 0, 40: 2}
    rows, ids, flat, sizes, amb = gather(tags, row_of)
    kept = [1, 4, 3, 0]  # ids 7, 7 (stable), 12, 40
    assert ids.tolist() == [7, 7, 12, 40]
    assert rows.tolist() == [5, 5, 0, 2]
    np.testing.assert_array_equal(flat, np.array([_expected_row(tags[k]) for k in kept]))
    assert sizes.tolist() == [0.0, 0.128, 0.128, 0.128]
    assert amb == [0.33, 0.33, None, 0.33]
    assert flat.dtype == np.float64 and flat.flags.c_contiguous


def test_gather_of_no_map_tag_is_empty():
    rows, ids, flat, sizes, amb = gather([_tag(np.random.default_rng(0), 5)], {})
    assert len(rows) == len(ids) == len(sizes) == len(amb) == 0 and flat.shape == (0, 24)


@pytest.mark.parametrize(
    ("edit", "error"),
    [
        (lambda t: t["poses"][0].update(p=[0.0, 1.0]), ValueError),  # 2 numbers for p
        (lambda t: t.update(corners_undist_px=[[0.0, 0.0]] * 3), ValueError),  # 3 corners
        (lambda t: t["poses"][0].update(reproj_err_px="x"), ValueError),  # not a number
        (lambda t: t["poses"][1].update(q=None), TypeError),
        (lambda t: t.update(poses=[t["poses"][0]] * 3), ValueError),  # 3 solutions
        (lambda t: t["poses"][0].pop("q"), KeyError),
    ],
)
def test_gather_rejects_a_malformed_tag(edit, error):
    t = _tag(np.random.default_rng(1), 3)
    edit(t)
    with pytest.raises(error):
        gather([t], {3: 0})


def _rigid(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def test_body_poses_match_scipy_and_numpy_compositions():
    rng = np.random.default_rng(7)
    n, m = 9, 20
    flat = np.array([_expected_row(_tag(rng, 1)) for _ in range(n)])
    scale = rng.uniform(0.5, 2.0, n)
    rows = rng.integers(0, m, n).astype(np.intp)
    T_WA_all = np.array([_rigid(rng) for _ in range(m)])
    T_CB = _rigid(rng)
    # q_map as MapCache builds it, from each row's q_WA and q_CB (an independent Hamilton product below)
    q_WA = Rotation.from_matrix(T_WA_all[:, :3, :3]).as_quat(scalar_first=True)
    q_CB = Rotation.from_matrix(T_CB[:3, :3]).as_quat(scalar_first=True)
    Rm = np.einsum("ijk,k->ij", HAMILTON, q_CB)
    L = np.einsum("ijk,nj->nik", HAMILTON, q_WA)
    q_map = np.matmul(Rm, L) * QUAT_CONJUGATE_SIGNS

    T_CA, T_WB, q_WB = body_poses(flat, scale, rows, T_WA_all, T_CB, q_map)
    for i in range(n):
        for j in range(2):
            q = flat[i, 8 * j + 3 : 8 * j + 7]
            R = Rotation.from_quat(q / np.linalg.norm(q), scalar_first=True).as_matrix()
            np.testing.assert_allclose(T_CA[i, j, :3, :3], R, atol=1e-14)
            np.testing.assert_allclose(T_CA[i, j, :3, 3], flat[i, 8 * j : 8 * j + 3] * scale[i], rtol=1e-15)
            np.testing.assert_array_equal(T_CA[i, j, 3], [0.0, 0.0, 0.0, 1.0])
        want = T_WA_all[rows[i]] @ np.linalg.inv(T_CA[i, 0]) @ T_CB
        np.testing.assert_allclose(T_WB[i], want, atol=1e-13)
        q_want = Rotation.from_matrix(want[:3, :3]).as_quat(scalar_first=True)
        q_want *= np.sign(q_want[0])
        np.testing.assert_allclose(q_WB[i], q_want, atol=1e-12)
        assert q_WB[i, 0] >= 0.0


def _camera() -> CameraModel:
    K = np.array([[610.0, 0.0, 352.0], [0.0, 604.0, 247.0], [0.0, 0.0, 1.0]])
    return CameraModel(720, 480, K, np.array([-0.28, 0.09, 0.0011, -0.0007, -0.012]))


def test_raw_metric_equals_forward_differences_of_distort_normalized():
    cam, h = _camera(), 0.05
    U = np.random.default_rng(5).uniform([0, 0], [720, 480], (200, 2))
    U[7] = np.nan
    W = raw_metric_plumb_bob(U, cam.fx, cam.fy, cam.cx, cam.cy, cam.D, h)
    xn = (U - cam.K[:2, 2]) / np.array([cam.fx, cam.fy])
    raw = cam.distort_normalized(np.concatenate([xn, xn + [h / cam.fx, 0.0], xn + [0.0, h / cam.fy]]))
    raw = raw.reshape(3, -1, 2)
    want = np.stack([(raw[1] - raw[0]) / h, (raw[2] - raw[0]) / h], axis=2)
    np.testing.assert_array_equal(W, want)  # the same doubles
    assert np.isnan(W[7]).all()


def test_raw_metric_is_the_lens_jacobian_of_opencv():
    cam = _camera()
    U = np.random.default_rng(6).uniform([40, 40], [680, 440], (50, 2))
    W = raw_metric_plumb_bob(U, cam.fx, cam.fy, cam.cx, cam.cy, cam.D, 0.05)

    def raw(u: np.ndarray) -> np.ndarray:  # undistorted pixel -> raw pixel, by cv2.projectPoints
        x = (u - cam.K[:2, 2]) / np.array([cam.fx, cam.fy])
        pts = np.c_[x, np.ones(len(x))].reshape(-1, 1, 3)
        return cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.D)[0].reshape(-1, 2)

    e = 1e-3
    for k in range(2):
        d = np.zeros(2)
        d[k] = e
        central = (raw(U + d) - raw(U - d)) / (2 * e)
        np.testing.assert_allclose(W[:, :, k], central, atol=2e-3)  # forward differences of 0.05 px
