# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""A Detections message's map tags as arrays, in one compiled pass: the estimators' front end.

Why compiled: every estimator starts a frame by reading its tags out of the message dicts
(ids, both IPPE poses, undistorted corners: 24 floats a tag) and turning each tag's best
pose into a body pose T_WB = T_WA · inv(T_CA) · T_CB with its quaternion. In Python that
was a loop of dict lookups and tuple unpacking, then a dozen numpy calls on (N, 4, 4)
arrays: ~0.36 ms of a 53-tag frame, a quarter of multitag's whole update on the live
camera, nearly all of it interpreter dispatch (0.12 ms here). multitag's raw-pixel metric
(the lens Jacobian at every corner, by forward differences) was ~15 numpy calls on (636, 2)
arrays, ~0.18 ms; here ~0.01 ms, the same doubles.

:func:`gather` reads the message and :func:`body_poses` does the pose algebra
(services/estimator/core.py's ``observations`` calls both); :func:`raw_metric_plumb_bob` is
multitag's metric for the plumb_bob lens. tests/core/test_obs_kernel.py checks them against
scipy's Rotation, numpy's inverse and products, the message read field by field, and
CameraModel.distort_normalized and cv2.projectPoints.
"""

from libc.math cimport INFINITY, NAN, sqrt

import numpy as np

cdef double EMPTY_POSE[8]
EMPTY_POSE[:] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, INFINITY]  # p, q, reproj_err_px of no solution


cdef inline void _put(double* row, Py_ssize_t k, object seq, Py_ssize_t n) except *:
    """row[k:k+n] = the n numbers of the sequence ``seq`` (ValueError unless it has exactly n)."""
    if len(seq) != n:
        raise ValueError(f"expected {n} numbers, got {len(seq)}")
    cdef Py_ssize_t j
    for j in range(n):
        row[k + j] = float(seq[j])


cdef void _pose(double* row, Py_ssize_t k, object pz) except *:
    """row[k:k+8] = p, q, reproj_err_px of one IPPE solution dict."""
    _put(row, k, pz["p"], 3)
    _put(row, k + 3, pz["q"], 4)
    row[k + 7] = float(pz["reproj_err_px"])


cdef void _tag(double* row, dict t) except *:
    """The 24 floats of one tag: 2 x [p, q, reproj_err_px], then 4 x [u, v] undistorted.

    A missing second (or first) solution is EMPTY_POSE (err inf), missing corners NaN.
    """
    cdef Py_ssize_t j
    poses = t.get("poses") or ()
    if len(poses) > 2:
        raise ValueError(f"a tag has at most 2 poses, got {len(poses)}")
    for j in range(2):
        if j < len(poses):
            _pose(row, 8 * j, poses[j])
        else:
            for i in range(8):
                row[8 * j + i] = EMPTY_POSE[i]
    c = t.get("corners_undist_px")
    if c is None:
        for j in range(8):
            row[16 + j] = NAN
        return
    if len(c) != 4:
        raise ValueError(f"expected 4 corners, got {len(c)}")
    for j in range(4):
        _put(row, 16 + 2 * j, c[j], 2)


def gather(list tags, dict row_of):
    """The map tags of a message: (map rows (n,), ids (n,), flat (n, 24), size_m (n,), ambiguity ratios).

    Tags whose id is not in ``row_of`` (id -> map row) are skipped. flat per tag: see
    :func:`_tag`; a missing ``size_m`` is 0, a missing ``ambiguity_ratio`` None. Rows are
    ordered by id, ascending (stable). A field that is not a number, or a list of the wrong
    length, raises ValueError or TypeError (a message of a wrong shape, counted by the caller).
    """
    cdef Py_ssize_t n_in = len(tags), n = 0, k
    ids = np.empty(n_in, dtype=np.int64)
    rows = np.empty(n_in, dtype=np.intp)
    flat = np.empty((n_in, 24))
    sizes = np.empty(n_in)
    cdef long long[::1] ids_v = ids
    cdef Py_ssize_t[::1] rows_v = rows
    cdef double[:, ::1] flat_v = flat
    cdef double[::1] sizes_v = sizes
    cdef dict t
    amb = []
    cdef bint sorted_ = True
    for k in range(n_in):
        t = tags[k]
        tid = int(t["id"])  # a Python int: an id of any size that is not in the map is skipped
        r = row_of.get(tid)
        if r is None:
            continue
        ids_v[n] = tid
        rows_v[n] = r
        _tag(&flat_v[n, 0], t)
        s = t.get("size_m")
        sizes_v[n] = float(s) if s else 0.0
        amb.append(t.get("ambiguity_ratio"))
        if n > 0 and ids_v[n] < ids_v[n - 1]:
            sorted_ = False
        n += 1
    ids, rows, flat, sizes = ids[:n], rows[:n], flat[:n], sizes[:n]
    if not sorted_:
        order = np.argsort(ids, kind="stable")
        ids, rows, flat, sizes = ids[order], rows[order], flat[order], sizes[order]
        amb = [amb[j] for j in order.tolist()]
    return rows, ids, flat, sizes, amb


cdef inline void _quat_rot(const double* q, double* R, Py_ssize_t stride) noexcept nogil:
    """Rows of the rotation of the unit quaternion q = [w, x, y, z] into R (row i at R + i * stride)."""
    cdef double w = q[0], x = q[1], y = q[2], z = q[3]
    R[0] = 1.0 - 2.0 * (y * y + z * z)
    R[1] = 2.0 * (x * y - w * z)
    R[2] = 2.0 * (x * z + w * y)
    R[stride] = 2.0 * (x * y + w * z)
    R[stride + 1] = 1.0 - 2.0 * (x * x + z * z)
    R[stride + 2] = 2.0 * (y * z - w * x)
    R[2 * stride] = 2.0 * (x * z - w * y)
    R[2 * stride + 1] = 2.0 * (y * z + w * x)
    R[2 * stride + 2] = 1.0 - 2.0 * (x * x + y * y)


def body_poses(const double[:, ::1] flat, const double[::1] scale, const Py_ssize_t[::1] rows,
               const double[:, :, ::1] T_WA_all, const double[:, ::1] T_CB, const double[:, :, ::1] q_map_all):
    """(T_CA (n, 2, 4, 4), T_WB (n, 4, 4), q_WB (n, 4)) of the tags gathered in ``flat``.

    T_CA: both solutions, quaternions normalised, translations times ``scale`` (map size /
    message size). T_WB = T_WA · inv(T_CA[:, 0]) · T_CB with T_WA = T_WA_all[rows]; q_WB =
    q_map_all[rows] @ q_CA[:, 0] (q_WA ⊗ conj(q_CA) ⊗ q_CB, MapCache.q_map), w >= 0.
    """
    cdef Py_ssize_t n = flat.shape[0], i, j, a, b, c
    T_CA = np.zeros((n, 2, 4, 4))
    T_WB = np.empty((n, 4, 4))
    q_WB = np.empty((n, 4))
    cdef double[:, :, :, ::1] tca = T_CA
    cdef double[:, :, ::1] twb = T_WB
    cdef double[:, ::1] qwb = q_WB
    cdef double q[4]
    cdef double A[4][4]  # inv(T_CA[:, 0]) · T_CB
    cdef double Rt[3][3]
    cdef double t[3]
    cdef double nq, s
    cdef const double* f
    cdef Py_ssize_t r
    with nogil:
        for i in range(n):
            f = &flat[i, 0]
            r = rows[i]
            for j in range(2):
                nq = sqrt(f[8 * j + 3] * f[8 * j + 3] + f[8 * j + 4] * f[8 * j + 4]
                          + f[8 * j + 5] * f[8 * j + 5] + f[8 * j + 6] * f[8 * j + 6])
                for a in range(4):
                    q[a] = f[8 * j + 3 + a] / nq
                _quat_rot(q, &tca[i, j, 0, 0], 4)
                for a in range(3):
                    tca[i, j, a, 3] = f[8 * j + a] * scale[i]
                tca[i, j, 3, 3] = 1.0
                if j == 0:
                    for a in range(4):
                        s = 0.0
                        for b in range(4):
                            s = s + q_map_all[r, a, b] * q[b]
                        qwb[i, a] = s
                    if qwb[i, 0] < 0:
                        for a in range(4):
                            qwb[i, a] = -qwb[i, a]
            # inv(T_CA) = [R^T, -R^T t]; A = inv(T_CA) · T_CB
            for a in range(3):
                for b in range(3):
                    Rt[a][b] = tca[i, 0, b, a]
            for a in range(3):
                t[a] = -(Rt[a][0] * tca[i, 0, 0, 3] + Rt[a][1] * tca[i, 0, 1, 3] + Rt[a][2] * tca[i, 0, 2, 3])
            for c in range(4):
                for a in range(3):
                    A[a][c] = (Rt[a][0] * T_CB[0, c] + Rt[a][1] * T_CB[1, c] + Rt[a][2] * T_CB[2, c]
                               + t[a] * T_CB[3, c])
                A[3][c] = T_CB[3, c]
            for a in range(4):
                for c in range(4):
                    s = 0.0
                    for b in range(4):
                        s = s + T_WA_all[r, a, b] * A[b][c]
                    twb[i, a, c] = s
    return T_CA, T_WB, q_WB


cdef inline void _plumb_bob(double x, double y, const double* k, double* out) noexcept nogil:
    """Distorted pixel of ideal normalized (x, y): camera_model.distort_normalized's operations, in its order."""
    cdef double r2 = x * x + y * y
    cdef double r4 = r2 * r2
    cdef double r6 = r4 * r2
    cdef double a1 = 2.0 * x * y
    cdef double cdist = 1.0 + k[0] * r2 + k[1] * r4 + k[4] * r6
    cdef double xd = x * cdist + k[2] * a1 + k[3] * (r2 + 2.0 * x * x)
    cdef double yd = y * cdist + k[2] * (r2 + 2.0 * y * y) + k[3] * a1
    if xd - xd != 0.0 or yd - yd != 0.0:  # not finite (NaN or inf): both NaN, as OpenCV
        out[0] = NAN
        out[1] = NAN
        return
    out[0] = xd * k[5] + k[7]
    out[1] = yd * k[6] + k[8]


def raw_metric_plumb_bob(const double[:, ::1] U, double fx, double fy, double cx, double cy,
                         const double[::1] D, double h):
    """d(raw px)/d(undistorted px) (M, 2, 2) at undistorted pixels U (M, 2) of a plumb_bob camera.

    Forward differences of step ``h`` px through the distortion, exactly the doubles of
    multitag's numpy version on CameraModel.distort_normalized (k1, k2, p1, p2, k3 = D).
    """
    cdef Py_ssize_t m = U.shape[0], i
    W = np.empty((m, 2, 2))
    cdef double[:, :, ::1] w = W
    cdef double k[9]
    k[0], k[1], k[2], k[3], k[4] = D[0], D[1], D[2], D[3], D[4]
    k[5], k[6], k[7], k[8] = fx, fy, cx, cy
    cdef double hx = h / fx, hy = h / fy, x, y
    cdef double p0[2]
    cdef double px[2]
    cdef double py[2]
    with nogil:
        for i in range(m):
            x = (U[i, 0] - cx) / fx
            y = (U[i, 1] - cy) / fy
            _plumb_bob(x, y, k, p0)
            _plumb_bob(x + hx, y + 0.0, k, px)
            _plumb_bob(x + 0.0, y + hy, k, py)
            w[i, 0, 0] = (px[0] - p0[0]) / h
            w[i, 1, 0] = (px[1] - p0[1]) / h
            w[i, 0, 1] = (py[0] - p0[0]) / h
            w[i, 1, 1] = (py[1] - p0[1]) / h
    return W
