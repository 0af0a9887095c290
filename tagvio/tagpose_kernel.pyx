# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Both refined IPPE poses of N square tags in one compiled loop (the numbers of tagvio.tagpose).

Why compiled: per tag the work is a few hundred flops (a homography, IPPE's two rotations,
their translations, two Gauss-Newton steps on 4 corners, a quaternion), which numpy spread
over ~150 array operations of N elements each: 0.55 ms of Python and dispatch for the 50
tags of a frame, 6 % of the detector itself. Here it is one pass over the tags, with the
same algebra, in the same order (tests/core/test_tagpose_kernel.py compares it with
OpenCV's SOLVEPNP_IPPE_SQUARE and with OpenCV's own refinement).

The algebra, per tag (tagvio.tagpose's module docstring has the references):

1. the homography H from the unit tag corners (-1, 1), (1, 1), (1, -1), (-1, -1) to the
   normalized corners (Heckbert's square-to-quad map), its Jacobian J at the tag centre v;
2. IPPE (Collins and Bartoli 2014): R_v takes the z axis onto the ray through v;
   A = B^-1 J with B = [I | -v] R_v[:, :2]; the two rotations R_v M and
   R_v D M D (D = diag(1, 1, -1)), M built from A / gamma (gamma: A's largest singular value);
3. each translation: the linear least-squares fit of the corners given its rotation;
4. ``iters`` Gauss-Newton steps on the pixel reprojection error (left perturbation
   R <- exp([w]x) R, t <- t + dt, damping 1e-9 x trace), then the RMS corner distance;
5. best first by that error, the quaternion (w >= 0, Shepperd's method as
   tagvio.geometry.rot_to_quat_batch), t scaled from half-size 1 to the tag's half size.

A degenerate quad, a solution behind the camera, a non-finite number or a singular normal
matrix marks the tag not ok (its numbers are then meaningless); the other tags are unaffected.
"""

from libc.math cimport cos, isfinite, sin, sqrt

import numpy as np

cdef double[4][2] UNIT = [[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]


cdef bint _ippe(const double[:, :, ::1] xn, Py_ssize_t i, double[2][3][3] R, double[2][3] t) noexcept nogil:
    """Both raw IPPE solutions of tag i (unit half-size); False where the quad is degenerate."""
    cdef double x0 = xn[i, 0, 0], x1 = xn[i, 1, 0], x2 = xn[i, 2, 0], x3 = xn[i, 3, 0]
    cdef double y0 = xn[i, 0, 1], y1 = xn[i, 1, 1], y2 = xn[i, 2, 1], y3 = xn[i, 3, 1]
    cdef double dx1 = x1 - x2, dx2 = x3 - x2, dx3 = x0 - x1 + x2 - x3
    cdef double dy1 = y1 - y2, dy2 = y3 - y2, dy3 = y0 - y1 + y2 - y3
    cdef double den = dx1 * dy2 - dx2 * dy1
    if den == 0.0:
        return False
    cdef double g = (dx3 * dy2 - dx2 * dy3) / den
    cdef double h = (dx1 * dy3 - dx3 * dy1) / den
    cdef double a = x1 - x0 + g * x1, b = x3 - x0 + h * x3, c = x0
    cdef double d = y1 - y0 + g * y1, e = y3 - y0 + h * y3, f = y0
    cdef double w = 0.5 * (g + h) + 1.0
    cdef double h00 = 0.5 * a / w, h01 = -0.5 * b / w, p = (0.5 * (a + b) + c) / w
    cdef double h10 = 0.5 * d / w, h11 = -0.5 * e / w, q = (0.5 * (d + e) + f) / w
    cdef double h20 = 0.5 * g / w, h21 = -0.5 * h / w
    # Jacobian of the homography at the tag centre
    cdef double j00 = h00 - h20 * p, j01 = h01 - h21 * p
    cdef double j10 = h10 - h20 * q, j11 = h11 - h21 * q
    # Rv: the rotation taking the z axis onto the ray (p, q, 1)
    cdef double nrm = sqrt(p * p + q * q + 1.0)
    cdef double ax = p / nrm, ay = q / nrm, az = 1.0 / nrm
    cdef double dd = 1.0 / (1.0 + az)
    cdef double[3][3] Rv
    Rv[0][0] = 1.0 - ax * ax * dd
    Rv[0][1] = -ax * ay * dd
    Rv[0][2] = ax
    Rv[1][0] = Rv[0][1]
    Rv[1][1] = 1.0 - ay * ay * dd
    Rv[1][2] = ay
    Rv[2][0] = -ax
    Rv[2][1] = -ay
    Rv[2][2] = 1.0 - (ax * ax + ay * ay) * dd
    # B = [I | -v] Rv[:, :2]; A = B^-1 J
    cdef double b00 = Rv[0][0] - p * Rv[2][0], b01 = Rv[0][1] - p * Rv[2][1]
    cdef double b10 = Rv[1][0] - q * Rv[2][0], b11 = Rv[1][1] - q * Rv[2][1]
    cdef double dt = 1.0 / (b00 * b11 - b01 * b10)
    cdef double a00 = dt * (b11 * j00 - b01 * j10), a01 = dt * (b11 * j01 - b01 * j11)
    cdef double a10 = dt * (b00 * j10 - b10 * j00), a11 = dt * (b00 * j11 - b10 * j01)
    cdef double ata00 = a00 * a00 + a01 * a01, ata01 = a00 * a10 + a01 * a11, ata11 = a10 * a10 + a11 * a11
    cdef double gamma = sqrt(0.5 * (ata00 + ata11 + sqrt((ata00 - ata11) ** 2 + 4.0 * ata01 * ata01)))
    if not gamma > 1e-12:
        return False
    cdef double r00 = a00 / gamma, r01 = a01 / gamma, r10 = a10 / gamma, r11 = a11 / gamma
    cdef double s0 = 1.0 - r00 * r00 - r10 * r10, s1 = 1.0 - r01 * r01 - r11 * r11
    cdef double bb0 = sqrt(s0) if s0 > 0.0 else 0.0
    cdef double bb1 = sqrt(s1) if s1 > 0.0 else 0.0
    if r00 * r01 + r10 * r11 > 0.0:
        bb1 = -bb1
    cdef double[3][3] M
    M[0][0], M[0][1], M[0][2] = r00, r01, r10 * bb1 - bb0 * r11
    M[1][0], M[1][1], M[1][2] = r10, r11, bb0 * r01 - r00 * bb1
    M[2][0], M[2][1], M[2][2] = bb0, bb1, r00 * r11 - r01 * r10
    cdef int r, k, s
    cdef double fc
    for r in range(3):  # R0 = Rv M; R1 = Rv D M D, D = diag(1, 1, -1)
        for k in range(3):
            R[0][r][k] = Rv[r][0] * M[0][k] + Rv[r][1] * M[1][k] + Rv[r][2] * M[2][k]
            fc = -1.0 if k == 2 else 1.0
            R[1][r][k] = (Rv[r][0] * M[0][k] + Rv[r][1] * M[1][k] - Rv[r][2] * M[2][k]) * fc
    # translation: least squares of u (Pz + tz) = Px + tx, v (Pz + tz) = Py + ty over the corners
    cdef double su = x0 + x1 + x2 + x3, sv = y0 + y1 + y2 + y3
    cdef double suv = x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3 + y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3
    cdef double bx, by, bz, P0, P1, P2, u, v, eu, ev, tz
    for s in range(2):
        bx = 0.0
        by = 0.0
        bz = 0.0
        for k in range(4):
            P0 = R[s][0][0] * UNIT[k][0] + R[s][0][1] * UNIT[k][1]
            P1 = R[s][1][0] * UNIT[k][0] + R[s][1][1] * UNIT[k][1]
            P2 = R[s][2][0] * UNIT[k][0] + R[s][2][1] * UNIT[k][1]
            u = xn[i, k, 0]
            v = xn[i, k, 1]
            eu = u * P2 - P0
            ev = v * P2 - P1
            bx += eu
            by += ev
            bz -= u * eu + v * ev
        tz = (bz + (su * bx + sv * by) / 4.0) / (suv - (su * su + sv * sv) / 4.0)
        t[s][0] = (bx + su * tz) / 4.0
        t[s][1] = (by + sv * tz) / 4.0
        t[s][2] = tz
        if not (tz > 0.0 and isfinite(t[s][0]) and isfinite(t[s][1])):
            return False
        for r in range(3):
            for k in range(3):
                if not isfinite(R[s][r][k]):
                    return False
    return True


cdef bint _solve6(double[6][6] A, double[6] b) noexcept nogil:
    """Solve A x = b in place (b <- x) by Cholesky; False when A is not positive definite."""
    cdef int i, j, k
    cdef double s
    for j in range(6):
        s = A[j][j]
        for k in range(j):
            s -= A[j][k] * A[j][k]
        if not s > 0.0:
            return False
        A[j][j] = sqrt(s)
        for i in range(j + 1, 6):
            s = A[i][j]
            for k in range(j):
                s -= A[i][k] * A[j][k]
            A[i][j] = s / A[j][j]
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= A[i][k] * b[k]
        b[i] = s / A[i][i]
    for i in range(5, -1, -1):
        s = b[i]
        for k in range(i + 1, 6):
            s -= A[k][i] * b[k]
        b[i] = s / A[i][i]
    return True


cdef double _refine(
    double[3][3] R, double[3] t, const double[:, :, ::1] obs, Py_ssize_t i,
    double fx, double sk, double cx, double fy, double cy, int iters,
) noexcept nogil:
    """Gauss-Newton on tag i's corners from (R, t) in place; the RMS corner error after (-1: failed)."""
    cdef double[6][6] H
    cdef double[6] g
    cdef double[6] Ju
    cdef double[6] Jv
    cdef double[3][3] E
    cdef double[3][3] Rn
    cdef double a0, a1, a2, P2, iz, x, y, fxy, fyy, ru, rv, gu0, gu1, gu2, gv1, gv2, tr, th, sn, cs
    cdef double kx, ky, kz, sse
    cdef int it, k, m, n
    for it in range(iters + 1):
        sse = 0.0
        for m in range(6):
            g[m] = 0.0
            for n in range(6):
                H[m][n] = 0.0
        for k in range(4):
            a0 = R[0][0] * UNIT[k][0] + R[0][1] * UNIT[k][1]
            a1 = R[1][0] * UNIT[k][0] + R[1][1] * UNIT[k][1]
            a2 = R[2][0] * UNIT[k][0] + R[2][1] * UNIT[k][1]
            P2 = a2 + t[2]
            iz = 1.0 / P2
            x = (a0 + t[0]) * iz
            y = (a1 + t[1]) * iz
            fxy = fx * x + sk * y
            fyy = fy * y
            ru = fxy + cx - obs[i, k, 0]
            rv = fyy + cy - obs[i, k, 1]
            sse += ru * ru + rv * rv
            if it == iters:
                continue
            gu0 = fx * iz
            gu1 = sk * iz
            gu2 = -fxy * iz
            gv1 = fy * iz
            gv2 = -fyy * iz
            Ju[0] = a1 * gu2 - a2 * gu1
            Ju[1] = a2 * gu0 - a0 * gu2
            Ju[2] = a0 * gu1 - a1 * gu0
            Ju[3] = gu0
            Ju[4] = gu1
            Ju[5] = gu2
            Jv[0] = a1 * gv2 - a2 * gv1
            Jv[1] = -a0 * gv2
            Jv[2] = a0 * gv1
            Jv[3] = 0.0
            Jv[4] = gv1
            Jv[5] = gv2
            for m in range(6):
                g[m] -= Ju[m] * ru + Jv[m] * rv
                for n in range(m + 1):
                    H[m][n] += Ju[m] * Ju[n] + Jv[m] * Jv[n]
        if it == iters:
            return sqrt(sse / 4.0)
        tr = 0.0
        for m in range(6):
            tr += H[m][m]
        for m in range(6):
            H[m][m] += 1e-9 * tr
        if not _solve6(H, g):
            return -1.0
        # R <- exp([w]x) R (Rodrigues), t <- t + dt
        th = sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
        if th > 0.0:
            kx, ky, kz = g[0] / th, g[1] / th, g[2] / th
            sn = sin(th)
            cs = 1.0 - cos(th)
            E[0][0] = 1.0 - cs * (ky * ky + kz * kz)
            E[0][1] = -sn * kz + cs * kx * ky
            E[0][2] = sn * ky + cs * kx * kz
            E[1][0] = sn * kz + cs * kx * ky
            E[1][1] = 1.0 - cs * (kx * kx + kz * kz)
            E[1][2] = -sn * kx + cs * ky * kz
            E[2][0] = -sn * ky + cs * kx * kz
            E[2][1] = sn * kx + cs * ky * kz
            E[2][2] = 1.0 - cs * (kx * kx + ky * ky)
            for m in range(3):
                for n in range(3):
                    Rn[m][n] = E[m][0] * R[0][n] + E[m][1] * R[1][n] + E[m][2] * R[2][n]
            for m in range(3):
                for n in range(3):
                    R[m][n] = Rn[m][n]
        t[0] += g[3]
        t[1] += g[4]
        t[2] += g[5]
    return -1.0


cdef void _quat(double[3][3] R, double* q) noexcept nogil:
    """[w, x, y, z] (w >= 0) of R: the largest of 4w^2, 4x^2, 4y^2, 4z^2 picks the row (Shepperd)."""
    cdef double[4][4] C
    C[0][0] = 1.0 + R[0][0] + R[1][1] + R[2][2]
    C[1][1] = 1.0 + R[0][0] - R[1][1] - R[2][2]
    C[2][2] = 1.0 - R[0][0] + R[1][1] - R[2][2]
    C[3][3] = 1.0 - R[0][0] - R[1][1] + R[2][2]
    C[0][1] = C[1][0] = R[2][1] - R[1][2]
    C[0][2] = C[2][0] = R[0][2] - R[2][0]
    C[0][3] = C[3][0] = R[1][0] - R[0][1]
    C[1][2] = C[2][1] = R[1][0] + R[0][1]
    C[1][3] = C[3][1] = R[0][2] + R[2][0]
    C[2][3] = C[3][2] = R[2][1] + R[1][2]
    cdef int k = 0, j
    for j in range(1, 4):
        if C[j][j] > C[k][k]:
            k = j
    cdef double s = 0.5 / sqrt(C[k][k])
    if C[k][0] < 0.0:
        s = -s
    for j in range(4):
        q[j] = C[k][j] * s


def ippe_poses(const double[:, :, ::1] xn, const double[:, :, ::1] undist, const double[::1] half,
               const double[:, ::1] K, int iters):
    """Both poses T_CA of N tags, best first: (q (N, 2, 4), t (N, 2, 3), err (N, 2), ok (N,)).

    Args:
        xn: (N, 4, 2) ideal normalized corners, det->p order.
        undist: (N, 4, 2) the same corners as undistorted pixels in K.
        half: (N,) half the tag edge, m (t is in metres).
        K: (3, 3) intrinsics (fx, skew, cx, fy, cy are read).
        iters: Gauss-Newton iterations per solution (0: the raw IPPE solutions).

    Returns:
        q: wxyz, w >= 0; t: m; err: RMS corner distance after refinement, px; ok: bool,
        False where the quad is degenerate, a solution lies behind the camera, or its
        refinement failed (the numbers of such a tag are NaN or meaningless).
    """
    cdef Py_ssize_t n = xn.shape[0], i
    if undist.shape[0] != n or half.shape[0] != n or xn.shape[1] != 4 or xn.shape[2] != 2 \
            or undist.shape[1] != 4 or undist.shape[2] != 2 or K.shape[0] != 3 or K.shape[1] != 3:
        raise ValueError("ippe_poses: xn and undist (N, 4, 2), half (N,), K (3, 3)")
    q_a = np.full((n, 2, 4), np.nan)
    t_a = np.full((n, 2, 3), np.nan)
    e_a = np.full((n, 2), np.nan)
    ok_a = np.zeros(n, dtype=np.bool_)
    cdef double[:, :, ::1] qo = q_a
    cdef double[:, :, ::1] to = t_a
    cdef double[:, ::1] eo = e_a
    cdef unsigned char[::1] oko = ok_a.view(np.uint8)
    cdef double fx = K[0, 0], sk = K[0, 1], cx = K[0, 2], fy = K[1, 1], cy = K[1, 2]
    cdef double[2][3][3] R
    cdef double[2][3] t
    cdef double[2] err
    cdef int s, j, b
    with nogil:
        for i in range(n):
            if not _ippe(xn, i, R, t):
                continue
            err[0] = _refine(R[0], t[0], undist, i, fx, sk, cx, fy, cy, iters)
            err[1] = _refine(R[1], t[1], undist, i, fx, sk, cx, fy, cy, iters)
            if not (err[0] >= 0.0 and err[1] >= 0.0 and t[0][2] > 0.0 and t[1][2] > 0.0):
                continue
            b = 1 if err[1] < err[0] else 0
            for s in range(2):
                _quat(R[b], &qo[i, s, 0])
                for j in range(3):
                    to[i, s, j] = t[b][j] * half[i]
                eo[i, s] = err[b]
                b = 1 - b
            oko[i] = isfinite(eo[i, 0]) and isfinite(eo[i, 1])
    return q_a, t_a, e_a, ok_a
