# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Pose from many world points in one compiled loop: the multitag estimator's Levenberg-Marquardt.

Why compiled: a joint solve over 30 tags (120 corners) takes ~3.4 LM iterations, each a
handful of numpy calls on (2, M) arrays, a 6x6 solve and an exp map: ~250 us a solve, of
which the arithmetic is a few tens of thousands of flops, the rest dispatch. Here each
iteration is one pass over the points (tests/core/test_pnp_kernel.py compares the result
with cv2.solvePnPRefineLM and scipy.optimize.least_squares, plain and robust, whitened).

The problem (services/estimator/methods/multitag.py's module docstring has the context):
camera-frame points X_C = R X + t of world points X, pixels of the pinhole (fx, fy, cx, cy)
minus the observed undistorted pixels U, optionally whitened per point by W (2x2,
d(raw px)/d(undistorted px): the residual then lives in raw pixels, where corner noise is
isotropic). Cost sum_m rho(|r_m|) with rho the loss ("none": s^2/2; "huber", "cauchy" at
scale k), minimised over the left perturbation X_C' = exp([dθ]x) X_C + dt.

- A point behind the camera (z <= 1e-6, or z NaN) gets IRLS weight 0 and the constant cost
  rho(1e4 k): it cannot pull the solution, and a step that moves more points behind costs
  more. A non-finite pixel or point in front makes the cost NaN: no step is then accepted
  and the pose stays where it started.
- IRLS: the normal equations J^T w J, J^T w r with w = rho'(s)/s at the current residuals,
  w = 1 for the plain loss; with the plain loss and every point in front the solve is
  unweighted and the "fewer than 3 weighted points" stop does not apply.
- Levenberg-Marquardt: damping H + lam diag(H + 1e-12), lam from 1e-6; a step that raises
  the cost is retried with lam x10, at most 4 attempts per iteration; after an accepted
  step lam x0.1 (floor 1e-9). The 6x6 system by LU with partial pivoting (a pivot below
  100 DBL_EPSILON: singular, retried like a failed step, as cv2.solve's DECOMP_LU).
- Stops: max_iter iterations; fewer than 3 points of positive weight; no acceptable step
  (the model promises a decrease below 1e-8 x cost or the step is below 1e-7: rounding
  makes every step "fail" at the optimum); after a step that lowered the cost by at most
  1e-8 x cost or moved by less than 1e-7 (largest component of (dt, dθ)).
- exp([w]x) by Rodrigues' formula as cv2.Rodrigues writes it (identity below DBL_EPSILON).
"""

from libc.math cimport INFINITY, NAN, cos, fabs, isnan, log1p, sin, sqrt

import numpy as np

cdef double DBL_EPS = 2.220446049250313e-16
cdef double FRONT = 1e-6  # z above this: in front of the camera (the solve's rule)
cdef double ZMIN = 1e-9   # projection divides by max(z, ZMIN)

ctypedef struct Pin:
    double fx, fy, cx, cy


cdef int _loss_code(str loss) except -1:
    if loss == "none":
        return 0
    if loss == "huber":
        return 1
    if loss == "cauchy":
        return 2
    raise ValueError(f"loss must be none, huber or cauchy, got {loss!r}")


cdef inline double _project(const double* R, const double* t, const double* X, const double* U,
                            const double* W, Py_ssize_t m, const Pin* c, double* xc, double* r) noexcept nogil:
    """X_C of point m into xc[0:3], its (whitened) residual into r[0:2]; returns z."""
    cdef double x0 = X[3 * m], x1 = X[3 * m + 1], x2 = X[3 * m + 2]
    cdef double x = R[0] * x0 + R[1] * x1 + R[2] * x2 + t[0]
    cdef double y = R[3] * x0 + R[4] * x1 + R[5] * x2 + t[1]
    cdef double z = R[6] * x0 + R[7] * x1 + R[8] * x2 + t[2]
    cdef double zs = z if z > ZMIN else ZMIN
    cdef double ru = (x / zs) * c.fx + (c.cx - U[2 * m])
    cdef double rv = (y / zs) * c.fy + (c.cy - U[2 * m + 1])
    if W != NULL:
        r[0] = W[4 * m] * ru + W[4 * m + 1] * rv
        r[1] = W[4 * m + 2] * ru + W[4 * m + 3] * rv
    else:
        r[0] = ru
        r[1] = rv
    xc[0] = x
    xc[1] = y
    xc[2] = z
    return z


cdef inline double _rho(double s, int loss, double k, double* w) noexcept nogil:
    """Robust cost rho(s) of a residual norm s, its IRLS weight into w (NaN s: NaN both)."""
    cdef double u
    if loss == 1:  # huber
        if s <= k:
            w[0] = 1.0
            return 0.5 * s * s
        w[0] = k / (s if not s < 1e-12 else 1e-12)
        return k * (s - 0.5 * k)
    if loss == 2:  # cauchy
        u = (s / k) * (s / k)
        w[0] = 1.0 / (1.0 + u)
        return 0.5 * k * k * log1p(u)
    w[0] = 1.0
    return 0.5 * s * s


cdef double _evaluate(const double* R, const double* t, const double* X, const double* U, const double* W,
                      Py_ssize_t M, const Pin* c, int loss, double k, double* xc, double* r, double* w,
                      bint* weighted) noexcept nogil:
    """Residuals, X_C and IRLS weights at (R, t); returns the cost (weighted: see the module docstring)."""
    cdef Py_ssize_t m
    cdef bint all_front = True
    cdef double cost = 0.0, q, rho_big, w_big
    for m in range(M):
        if not _project(R, t, X, U, W, m, c, &xc[3 * m], &r[2 * m]) > FRONT:
            all_front = False
    weighted[0] = loss != 0 or not all_front
    if not weighted[0]:
        for m in range(M):
            w[m] = 1.0
            cost += 0.5 * (r[2 * m] * r[2 * m] + r[2 * m + 1] * r[2 * m + 1])
        return cost
    rho_big = _rho(1e4 * k, loss, k, &w_big)
    for m in range(M):
        if xc[3 * m + 2] > FRONT:
            q = r[2 * m] * r[2 * m] + r[2 * m + 1] * r[2 * m + 1]
            if loss == 0:
                w[m] = 1.0
                cost += 0.5 * q
            else:
                cost += _rho(sqrt(q), loss, k, &w[m])
        else:
            w[m] = 0.0
            cost += rho_big
    return cost


cdef inline void _jac(const double* xc, const double* W, Py_ssize_t m, const Pin* c, bint clamp,
                      double* Ju, double* Jv) noexcept nogil:
    """d r_m / d (dt, dθ), the u and v rows (whitened by W); clamp: z <= 1e-6 taken as 1 (weight 0 there)."""
    cdef double z = xc[2]
    if clamp and not z > FRONT:
        z = 1.0
    cdef double iz = 1.0 / z, xn = xc[0] / z, yn = xc[1] / z
    cdef double u = xn * -c.fx, v = yn * -c.fy
    cdef double a[6]
    cdef double b[6]
    a[0] = c.fx * iz
    a[1] = 0.0
    a[2] = u * iz
    a[3] = u * yn
    a[4] = c.fx - u * xn
    a[5] = yn * -c.fx
    b[0] = 0.0
    b[1] = c.fy * iz
    b[2] = v * iz
    b[3] = v * yn - c.fy
    b[5] = xn * c.fy
    b[4] = b[5] * yn
    cdef int i
    if W == NULL:
        for i in range(6):
            Ju[i] = a[i]
            Jv[i] = b[i]
    else:
        for i in range(6):
            Ju[i] = W[4 * m] * a[i] + W[4 * m + 1] * b[i]
            Jv[i] = W[4 * m + 2] * a[i] + W[4 * m + 3] * b[i]


cdef void _normal(const double* xc, const double* r, const double* w, const double* W, Py_ssize_t M,
                  const Pin* c, bint clamp, double* H, double* g) noexcept nogil:
    """H = J^T w J (6x6, row-major, symmetric) and, with r, g = J^T w r; w NULL: unit weights.

    The sums run in local arrays over full rows (fixed bounds: the compiler keeps them out
    of reach of the input pointers and vectorises the rows).
    """
    cdef double Ju[6]
    cdef double Jv[6]
    cdef double A[36]
    cdef double b[6]
    cdef double wm, au, av, ru, rv
    cdef Py_ssize_t m
    cdef int i, j
    for i in range(36):
        A[i] = 0.0
    for i in range(6):
        b[i] = 0.0
    for m in range(M):
        _jac(&xc[3 * m], W, m, c, clamp, Ju, Jv)
        wm = 1.0 if w == NULL else w[m]
        ru = 0.0 if r == NULL else r[2 * m]
        rv = 0.0 if r == NULL else r[2 * m + 1]
        for i in range(6):
            au = Ju[i] * wm
            av = Jv[i] * wm
            for j in range(6):
                A[6 * i + j] += au * Ju[j] + av * Jv[j]
            b[i] += au * ru + av * rv
    for i in range(6):
        g[i] = b[i]
        for j in range(6):
            H[6 * i + j] = A[6 * i + j] if j >= i else A[6 * j + i]


cdef bint _lu_solve(double* A, double* b) noexcept nogil:
    """Solve the 6x6 A x = b in place (b <- x), Gaussian elimination with partial pivoting.

    False when a pivot is below 100 DBL_EPSILON in magnitude (cv2.solve's DECOMP_LU rule).
    """
    cdef int i, j, k, p
    cdef double f, s
    for i in range(6):
        p = i
        for j in range(i + 1, 6):
            if fabs(A[6 * j + i]) > fabs(A[6 * p + i]):
                p = j
        if fabs(A[6 * p + i]) < 100.0 * DBL_EPS:
            return False
        if p != i:
            for j in range(i, 6):
                A[6 * i + j], A[6 * p + j] = A[6 * p + j], A[6 * i + j]
            b[i], b[p] = b[p], b[i]
        for j in range(i + 1, 6):
            f = A[6 * j + i] / A[6 * i + i]
            for k in range(i + 1, 6):
                A[6 * j + k] -= f * A[6 * i + k]
            b[j] -= f * b[i]
    for i in range(5, -1, -1):
        s = b[i]
        for k in range(i + 1, 6):
            s -= A[6 * i + k] * b[k]
        b[i] = s / A[6 * i + i]
    return True


cdef void _rodrigues(const double* w, double* E) noexcept nogil:
    """exp([w]x) into E (3x3 row-major): cos I + (1 - cos) k k^T + sin [k]x, k = w / |w|."""
    cdef double th = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    cdef int i
    if th < DBL_EPS:
        for i in range(9):
            E[i] = 1.0 if i % 4 == 0 else 0.0
        return
    cdef double cs = cos(th), sn = sin(th), c1 = 1.0 - cs, it = 1.0 / th
    cdef double kx = w[0] * it, ky = w[1] * it, kz = w[2] * it
    E[0] = cs + c1 * kx * kx
    E[1] = c1 * kx * ky - sn * kz
    E[2] = c1 * kx * kz + sn * ky
    E[3] = c1 * kx * ky + sn * kz
    E[4] = cs + c1 * ky * ky
    E[5] = c1 * ky * kz - sn * kx
    E[6] = c1 * kx * kz - sn * ky
    E[7] = c1 * ky * kz + sn * kx
    E[8] = cs + c1 * kz * kz


cdef inline double _pymax(double a, double b) noexcept nogil:
    """Python's max(a, b): a unless b > a (a NaN stays NaN)."""
    return b if b > a else a


cdef double _max_abs(const double* d) noexcept nogil:
    """The largest |d_i| of the 6-vector, NaN if one is."""
    cdef double m = 0.0
    cdef int i
    for i in range(6):
        if isnan(d[i]):
            return NAN
        if fabs(d[i]) > m:
            m = fabs(d[i])
    return m


ctypedef struct Problem:
    const double* X
    const double* U
    const double* W
    Py_ssize_t M
    Pin c
    int loss
    double k


ctypedef struct State:
    double R[9]
    double t[3]
    double* xc
    double* r
    double* w
    bint weighted
    double cost


cdef inline void _evaluate_state(const Problem* pb, State* s) noexcept nogil:
    s.cost = _evaluate(s.R, s.t, pb.X, pb.U, pb.W, pb.M, &pb.c, pb.loss, pb.k, s.xc, s.r, s.w, &s.weighted)


cdef bint _damped_step(const Problem* pb, const double* H, const double* g, const State* cur, State* nxt,
                       double* lam, double* d) noexcept nogil:
    """The first of up to 4 damped steps from cur that does not raise its cost, evaluated into nxt.

    False when none does, or at the optimum (see the module docstring); lam is left at the
    damping of the accepted step.
    """
    cdef double A[36]
    cdef double E[9]
    cdef double dH[6]
    cdef double pred, dHd
    cdef int attempt, i, j
    for i in range(6):
        dH[i] = H[7 * i] + 1e-12
    for attempt in range(4):
        for i in range(36):
            A[i] = H[i]
        for i in range(6):
            A[7 * i] += lam[0] * dH[i]
            d[i] = g[i]
        if not _lu_solve(A, d):
            lam[0] *= 10.0
            continue
        for i in range(6):
            d[i] = -d[i]
        _rodrigues(&d[3], E)
        for i in range(3):
            for j in range(3):
                nxt.R[3 * i + j] = E[3 * i] * cur.R[j] + E[3 * i + 1] * cur.R[3 + j] + E[3 * i + 2] * cur.R[6 + j]
            nxt.t[i] = E[3 * i] * cur.t[0] + E[3 * i + 1] * cur.t[1] + E[3 * i + 2] * cur.t[2] + d[i]
        _evaluate_state(pb, nxt)
        if nxt.cost <= cur.cost:
            return True
        pred = 0.0
        for i in range(6):
            dHd = 0.0
            for j in range(6):
                dHd += H[6 * i + j] * d[j]
            pred -= g[i] * d[i] + 0.5 * d[i] * dHd
        if pred <= 1e-8 * _pymax(cur.cost, 1e-30) or _max_abs(d) < 1e-7:
            return False
        lam[0] *= 10.0
    return False


cdef int _lm(const Problem* pb, State* s0, State* s1, int max_iter) noexcept nogil:
    """Levenberg-Marquardt from s0 (evaluated); returns which state (0 | 1) holds the solution."""
    cdef State* cur = s0
    cdef State* nxt = s1
    cdef State* tmp
    cdef double H[36]
    cdef double g[6]
    cdef double d[6]
    cdef double lam = 1e-6, cost
    cdef Py_ssize_t m, n_pos
    cdef int it
    cdef bint done
    for it in range(max_iter):
        if cur.weighted:
            n_pos = 0
            for m in range(pb.M):
                if cur.w[m] > 0.0:
                    n_pos += 1
            if n_pos < 3:
                break
        _normal(cur.xc, cur.r, cur.w, pb.W, pb.M, &pb.c, True, H, g)
        if not _damped_step(pb, H, g, cur, nxt, &lam, d):
            break
        cost = cur.cost
        done = cost - nxt.cost <= 1e-8 * _pymax(cost, 1e-30) or _max_abs(d) < 1e-7
        tmp = cur
        cur = nxt
        nxt = tmp
        lam = _pymax(lam * 0.1, 1e-9)
        if done:
            break
    return 0 if cur == s0 else 1


cdef const double[:, ::1] _rows(a, Py_ssize_t cols, str what):
    """``a`` as a C-contiguous float64 (M, cols) view, copied only when it is not one already."""
    cdef const double[:, ::1] v
    try:
        v = a
    except (ValueError, TypeError):
        v = np.ascontiguousarray(a, dtype=np.float64)
    if v.shape[1] != cols:
        raise ValueError(f"{what}: expected (M, {cols}), got {np.shape(a)}")
    return v


cdef const double* _metric(W, Py_ssize_t M, list keep) except? NULL:
    """The flat (M, 2, 2) whitening W (NULL for None or M = 0); ``keep`` holds the array alive."""
    if W is None:
        return NULL
    cdef const double[:, ::1] v = _rows(np.reshape(W, (-1, 4)), 4, "W (M, 2, 2)")
    if v.shape[0] != M:
        raise ValueError(f"W: expected ({M}, 2, 2), got {np.shape(W)}")
    keep.append(v)
    return &v[0, 0] if M else NULL


cdef void _start(State* s, const double[:, :] R, const double[:] t) except *:
    if R.shape[0] != 3 or R.shape[1] != 3 or t.shape[0] != 3:
        raise ValueError("R (3, 3) and t (3,) expected")
    cdef int i, j
    for i in range(3):
        for j in range(3):
            s.R[3 * i + j] = R[i, j]
        s.t[i] = t[i]


cdef int _problem(Problem* pb, X, U, W, double fx, double fy, double cx, double cy, list keep) except -1:
    """Fill pb's points (X (M, 3), U (M, 2), W) and pinhole; ``keep`` holds the arrays alive."""
    cdef const double[:, ::1] Xv = _rows(X, 3, "X")
    cdef const double[:, ::1] Uv = _rows(U, 2, "U")
    if Uv.shape[0] != Xv.shape[0]:
        raise ValueError(f"X and U: as many points, got {Xv.shape[0]} and {Uv.shape[0]}")
    keep.append(Xv)
    keep.append(Uv)
    pb.M = Xv.shape[0]
    pb.X = &Xv[0, 0] if pb.M else NULL
    pb.U = &Uv[0, 0] if pb.M else NULL
    pb.W = _metric(W, pb.M, keep)
    pb.c.fx, pb.c.fy, pb.c.cx, pb.c.cy = fx, fy, cx, cy
    return 0


def lm_pose(const double[:, :] R, const double[:] t, X, U, W, str loss, double scale, int max_iter,
            double fx, double fy, double cx, double cy):
    """Levenberg-Marquardt refinement of T_CW (R, t): (R (3, 3), t (3,), r (M, 2), X_C (M, 3)).

    Args:
        R, t: the start, (3, 3) and (3,).
        X: (M, 3) world points; U: (M, 2) their undistorted pixels.
        W: (M, 2, 2) per-point whitening d(raw px)/d(undistorted px), or None.
        loss: "none" | "huber" | "cauchy"; scale: its scale k (px); max_iter: iterations.
        fx, fy, cx, cy: the pinhole of U.

    Returns:
        The solution and, at it, the (whitened) residuals r and the camera-frame points.
        The module docstring gives the cost, the schedule and the stops.

    Raises:
        ValueError: on an unknown loss, a scale that is not positive, or shapes that do not fit.
    """
    cdef Problem pb
    cdef list keep = []
    if not scale > 0.0:
        raise ValueError(f"lm_pose: scale must be positive, got {scale}")
    pb.loss, pb.k = _loss_code(loss), scale
    _problem(&pb, X, U, W, fx, fy, cx, cy, keep)
    cdef Py_ssize_t M = pb.M
    xc_a = np.empty((2, M, 3))
    r_a = np.empty((2, M, 2))
    w_a = np.empty((2, M))
    cdef double[:, :, ::1] xcv = xc_a
    cdef double[:, :, ::1] rv = r_a
    cdef double[:, ::1] wv = w_a
    cdef State st[2]
    _start(&st[0], R, t)
    cdef int k
    for k in range(2):
        st[k].xc = &xcv[k, 0, 0] if M else NULL
        st[k].r = &rv[k, 0, 0] if M else NULL
        st[k].w = &wv[k, 0] if M else NULL
    with nogil:
        _evaluate_state(&pb, &st[0])
        k = _lm(&pb, &st[0], &st[1], max_iter)
    R_out = np.empty((3, 3))
    t_out = np.empty(3)
    cdef double[:, ::1] Ro = R_out
    cdef double[::1] to = t_out
    cdef int i, j
    for i in range(3):
        for j in range(3):
            Ro[i, j] = st[k].R[3 * i + j]
        to[i] = st[k].t[i]
    return R_out, t_out, r_a[k], xc_a[k]


def residuals(const double[:, :] R, const double[:] t, X, U, W, double fx, double fy, double cx, double cy):
    """(r (M, 2) = pinhole projection of R X + t minus U in px, whitened by W; X_C (M, 3)).

    The projection divides by max(z, 1e-9): points behind the camera give finite, meaningless
    residuals (the callers read z).
    """
    cdef Problem pb
    cdef list keep = []
    _problem(&pb, X, U, W, fx, fy, cx, cy, keep)
    cdef State s
    _start(&s, R, t)
    r_a = np.empty((pb.M, 2))
    xc_a = np.empty((pb.M, 3))
    cdef double[:, ::1] rv = r_a
    cdef double[:, ::1] xv = xc_a
    cdef Py_ssize_t m
    with nogil:
        for m in range(pb.M):
            _project(s.R, s.t, pb.X, pb.U, pb.W, m, &pb.c, &xv[m, 0], &rv[m, 0])
    return r_a, xc_a


def sq_errors(hyp, X, U, W, double fx, double fy, double cx, double cy):
    """Squared (whitened) reprojection errors (H, M) of each pose hyp (H, 4, 4) T_CW; inf behind (z <= 1e-9)."""
    cdef Problem pb
    cdef list keep = []
    _problem(&pb, X, U, W, fx, fy, cx, cy, keep)
    cdef const double[:, ::1] T = _rows(np.reshape(hyp, (-1, 16)), 16, "hyp (H, 4, 4)")
    cdef Py_ssize_t H = T.shape[0], h, m
    out = np.empty((H, pb.M))
    cdef double[:, ::1] ov = out
    cdef double R[9]
    cdef double tr[3]
    cdef double xc[3]
    cdef double r[2]
    cdef int i, j
    with nogil:
        for h in range(H):
            for i in range(3):
                for j in range(3):
                    R[3 * i + j] = T[h, 4 * i + j]
                tr[i] = T[h, 4 * i + 3]
            for m in range(pb.M):
                if _project(R, tr, pb.X, pb.U, pb.W, m, &pb.c, xc, r) > ZMIN:
                    ov[h, m] = r[0] * r[0] + r[1] * r[1]
                else:
                    ov[h, m] = INFINITY
    return out


def normal_matrix(Xc, W, double fx, double fy):
    """J^T J (6, 6) of the pinhole residuals at camera-frame points Xc (M, 3), whitened by W (M, 2, 2) or None.

    J: d r / d (dt, dθ) of the left perturbation, as in lm_pose (no clamp: every z must be > 0).
    """
    cdef const double[:, ::1] Xv = _rows(Xc, 3, "Xc")
    cdef list keep = []
    cdef Py_ssize_t M = Xv.shape[0]
    cdef const double* Wp = _metric(W, M, keep)
    cdef const double* Xp = &Xv[0, 0] if M else NULL
    H = np.empty((6, 6))
    cdef double[:, ::1] Hv = H
    cdef double g[6]
    cdef Pin c
    c.fx, c.fy, c.cx, c.cy = fx, fy, 0.0, 0.0
    with nogil:
        _normal(Xp, NULL, NULL, Wp, M, &c, False, &Hv[0, 0], g)
    return H
