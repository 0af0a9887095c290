# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""libapriltag's detections as arrays, read in one compiled pass over the C structs.

Why compiled: after each ``apriltag_detector_detect`` the detector copied every
``apriltag_detection_t`` out of the library's zarray with one ``ctypes.string_at`` per tag,
joined the bytes and split them by a structured dtype: ~70 us of a 55-tag frame, nearly
all of it ctypes and numpy call overhead (here ~5 us). The struct is declared as in
apriltag.h, so the C compiler lays it out as the library does (112 bytes on 64-bit
platforms, checked by the test); the numbers are the library's, minus the pixel offset.
tests/core/test_apriltag_kernel.py compares it with the struct read through ctypes.
"""

from libc.stdint cimport uintptr_t

import numpy as np


cdef struct apriltag_detection_t:
    void* family
    int id
    int hamming
    float decision_margin
    void* H
    double c[2]
    double p[4][2]


DETECTION_BYTES = sizeof(apriltag_detection_t)
"""sizeof(apriltag_detection_t) as this build lays it out (the library's is 112 on 64 bits)."""


def read_detections(uintptr_t data, Py_ssize_t n, double offset):
    """(ids, hamming, decision_margin, centers (n, 2), corners (n, 4, 2)) of a zarray's detections.

    ``data``: the zarray's ``data`` (an array of n ``apriltag_detection_t*``); ``offset`` is
    subtracted from every coordinate (the library's pixel centre convention to OpenCV's).
    """
    if n < 0:
        raise ValueError(f"negative detection count {n}")
    if n and data == 0:
        raise ValueError("a zarray of detections without data")
    ids = np.empty(n, np.int64)
    ham = np.empty(n, np.int64)
    margin = np.empty(n, np.float64)
    centers = np.empty((n, 2), np.float64)
    corners = np.empty((n, 4, 2), np.float64)
    cdef long long[::1] vi = ids, vh = ham
    cdef double[::1] vm = margin
    cdef double[:, ::1] vc = centers
    cdef double[:, :, ::1] vp = corners
    cdef apriltag_detection_t** dets = <apriltag_detection_t**>data
    cdef apriltag_detection_t* d
    cdef Py_ssize_t i, k
    for i in range(n):
        d = dets[i]
        if d == NULL:
            raise ValueError(f"detection {i} of {n} is a null pointer")
        vi[i] = d.id
        vh[i] = d.hamming
        vm[i] = d.decision_margin
        vc[i, 0] = d.c[0] - offset
        vc[i, 1] = d.c[1] - offset
        for k in range(4):
            vp[i, k, 0] = d.p[k][0] - offset
            vp[i, k, 1] = d.p[k][1] - offset
    return ids, ham, margin, centers, corners
