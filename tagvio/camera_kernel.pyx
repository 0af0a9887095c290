# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""plumb_bob undistortion of pixels, OpenCV's iteration compiled: the same doubles, ~2.6x faster.

Why compiled: the detector undoes the lens on every corner of every tag (~220 points a
frame), and cv2.undistortPoints with the criteria tagvio uses (40 iterations or a 1e-10 px
reprojection error) spends ~67 us a frame there; this loop takes ~26 us, the rest being the
binding's conversions and OpenCV's general form (14 coefficients, the tilt matrices, R and
P applied as identities). This is that loop
(OpenCV 5's modules/3d/src/undistort.dispatch.cpp, ``undistortPointsInternal``, no R, no
P, no tilt, k4..k6 = s1..s4 = 0) written out in the same operation order, so it returns
the same doubles: tests/core/test_camera_kernel.py compares it with cv2.undistortPoints
bit for bit on random lenses and pixels and on every shipped camera. Past a strong lens's
fold (where r (1 + k1 r^2 + k2 r^4 + k3 r^6) stops growing: no unique inverse, often in no
image) the iteration has no good answer and OpenCV 5.1's binary returns other numbers than
this loop of its source (there a pixel has two preimages or none, and the test compares
them only inside the fold). Like OpenCV, it ignores the
skew K[0, 1] (CameraModel.normalize only calls it for plumb_bob with distortion).
"""

from libc.math cimport sqrt

import numpy as np

cdef int _MAX_ITER = 40
cdef double _EPS_PX = 1e-10
MAX_ITER = _MAX_ITER
"""OpenCV's TERM_CRITERIA_COUNT of the iteration (CameraModel.normalize's criteria)."""
EPS_PX = _EPS_PX
"""OpenCV's TERM_CRITERIA_EPS: stop when the point re-distorted lands this close (px)."""


def undistort_plumb_bob(const double[:, ::1] px, double fx, double fy, double cx, double cy,
                        const double[::1] D):
    """Ideal normalized coordinates (N, 2) of distorted pixels (N, 2), D = k1, k2, p1, p2, k3.

    Per point: x <- (x0 - tangential(x)) / radial(x) from the pinhole normalisation x0,
    until MAX_ITER steps or until x, distorted and projected again, is within EPS_PX of the
    pixel; a radial factor gone negative (far outside the lens's valid field) returns x0,
    as OpenCV does.
    """
    if D.shape[0] != 5:
        raise ValueError(f"plumb_bob needs 5 coefficients, got {D.shape[0]}")
    if px.shape[1] != 2:
        raise ValueError(f"pixels must be (N, 2), got (N, {px.shape[1]})")
    cdef Py_ssize_t n = px.shape[0], i
    out = np.empty((n, 2))
    cdef double[:, ::1] o = out
    cdef double k1 = D[0], k2 = D[1], p1 = D[2], p2 = D[3], k3 = D[4]
    cdef double ifx = 1.0 / fx, ify = 1.0 / fy
    cdef double u, v, x, y, x0, y0, r2, r4, icdist, dx, dy, err, cdist, xd, yd, ex, ey
    cdef int j
    with nogil:
        for i in range(n):
            u = px[i, 0]
            v = px[i, 1]
            x0 = (u - cx) * ifx
            y0 = (v - cy) * ify
            x = x0
            y = y0
            err = 1.7976931348623157e308
            j = 0
            while j < _MAX_ITER and not err < _EPS_PX:
                r2 = x * x + y * y
                icdist = 1.0 / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
                if icdist < 0:
                    x = x0
                    y = y0
                    break
                dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
                dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
                x = (x0 - dx) * icdist
                y = (y0 - dy) * icdist
                r2 = x * x + y * y
                r4 = r2 * r2
                cdist = 1 + k1 * r2 + k2 * r4 + k3 * (r4 * r2)
                xd = x * cdist + p1 * (2 * x * y) + p2 * (r2 + 2 * x * x)
                yd = y * cdist + p1 * (r2 + 2 * y * y) + p2 * (2 * x * y)
                ex = (xd * fx + cx) - u
                ey = (yd * fy + cy) - v
                err = sqrt(ex * ex + ey * ey)
                j += 1
            o[i, 0] = x
            o[i, 1] = y
    return out
