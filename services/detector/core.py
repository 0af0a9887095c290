"""Detector core: AprilTag 3 detection (pupil-apriltags' libapriltag) plus both IPPE poses per tag.

Pure: no Zenoh, no clock reads except ``time.perf_counter`` for the reported ``detector_ms``.
The same object runs in the live service and in lockstep experiments::

    core = DetectorCore(config, tag_map, camera)
    msg = core.detect(gray, stamp_ns=frame["stamp_ns"], seq=1, frame_seq=frame["seq"], camera_name="down")
    # msg is a tagvio.Detections/1 dict, ready for wire.encode

Pipeline per frame (one C call, then a handful of numpy calls for ALL tags at once):

1. ``apriltag_detector_detect`` on the grey image through a lean ctypes loop
   (:class:`LibDetector`: the same library and detector struct pupil-apriltags builds, read
   in one pass instead of pupil's per-detection Python objects, so the core costs about
   what a bare ``pupil_apriltags.Detector.detect`` costs).
2. Pixel convention: the C library reports coordinates 0.5 px larger than OpenCV's (its
   pixel centres are at +0.5). Every pixel this core returns is OpenCV-convention: the
   centre of the top-left pixel is (0, 0); 0.5 is subtracted here, once.
3. Ids absent from the map are dropped and listed in ``unknown_ids``; detections with
   ``decision_margin < min_decision_margin`` are dropped (counted, not listed).
4. Corners undistorted with the camera model (plumb_bob or equidistant) into the same K;
   the raw corners are kept.
5. Per tag, both solutions T_CA of the planar ambiguity by IPPE [1] (the square special case
   OpenCV calls SOLVEPNP_IPPE_SQUARE), vectorised over tags (:func:`ippe_square`), their RMS
   corner reprojection errors in undistorted pixels, best first, and
   ``ambiguity_ratio = err_best / err_alt`` (near 0: clear; near 1: ambiguous).

Object points are :func:`tagvio.tagmap.tag_corners_local` (the C library's det->p order:
(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2) in the tag frame x right, y down, z into
the tag). That is exactly the order SOLVEPNP_IPPE_SQUARE requires, so no reordering is
needed; the tests check :func:`ippe_square` against ``cv2.solvePnPGeneric`` on these points.

[1] T. Collins, A. Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014.
"""

from __future__ import annotations

import contextlib
import ctypes
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from services.detector.config import Config
from services.detector.libapriltag import CDetector, DetectorKnobs, ZArray
from tagvio.apriltag_c import ImageU8
from tagvio.camera_model import CameraModel
from tagvio.errors import TagvioError
from tagvio.tagfamily import DEFAULT_FAMILY, FAMILIES
from tagvio.tagmap import TagMap

__all__ = [
    "PIXEL_OFFSET",
    "DetectorCore",
    "DetectorStats",
    "FrameError",
    "LibDetector",
    "RawDetections",
    "frame_to_gray",
    "ippe_square",
    "make_detector",
    "refine_poses",
    "rot_to_quat_batch",
]

PIXEL_OFFSET = 0.5
"""C library pixel coordinate minus OpenCV pixel coordinate of the same point."""

F64 = NDArray[np.float64]

# apriltag_detection_t of libapriltag 3 (apriltag.h), x86-64 / aarch64 layout:
# family*, int id, int hamming, float decision_margin, (pad), matd_t* H, double c[2], double p[4][2]
_DET_DTYPE = np.dtype(
    {
        "names": ["id", "hamming", "decision_margin", "c", "p"],
        "formats": ["<i4", "<i4", "<f4", ("<f8", (2,)), ("<f8", (4, 2))],
        "offsets": [8, 12, 16, 32, 48],
        "itemsize": 112,
    }
)

# Unit tag corners (tag_corners_local(2)[:, :2]): the C library's det->p order.
_UNIT = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
_UNIT3 = np.concatenate([_UNIT, np.zeros((4, 1))], axis=1)  # tag_corners_local(2)


class FrameError(TagvioError):
    """A Frame message whose pixels cannot be turned into a grey image."""


def frame_to_gray(frame: dict[str, Any]) -> NDArray[np.uint8]:
    """The grey uint8 image of a validated tagvio.Frame/1 message (mono8, bgr8 or JPEG).

    mono8 is a zero-copy view of the message bytes. Raises FrameError for a JPEG that does
    not decode or whose size differs from the declared width x height.
    """
    enc = frame["encoding"]
    w, h = int(frame["width"]), int(frame["height"])
    data = frame["data"]
    buf = np.frombuffer(data, dtype=np.uint8)
    if enc == "mono8":
        return buf.reshape(h, w)
    if enc == "bgr8":
        return cv2.cvtColor(buf.reshape(h, w, 3), cv2.COLOR_BGR2GRAY)
    if enc == "jpeg":
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
        if img is None:
            raise FrameError(f"JPEG frame of {buf.size} bytes does not decode")
        if img.shape != (h, w):
            raise FrameError(f"JPEG decodes to {img.shape[1]}x{img.shape[0]}, frame says {w}x{h}")
        return img
    raise FrameError(f"unsupported encoding {enc!r}")


class RawDetections(NamedTuple):
    """Detections of one image straight from the library, pixel coordinates OpenCV-convention."""

    ids: NDArray[np.int64]
    """(N,) tag ids."""
    hamming: NDArray[np.int64]
    """(N,) corrected bit errors."""
    decision_margin: NDArray[np.float64]
    """(N,) decode quality (higher is better)."""
    centers: F64
    """(N, 2) tag centre, px."""
    corners: F64
    """(N, 4, 2) corners in det->p order, px."""


def _empty_raw() -> RawDetections:
    return RawDetections(
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 4, 2))
    )


class LibDetector:
    """One AprilTag 3 detector from the libapriltag that pupil-apriltags bundles, lean ctypes loop.

    Built directly on the C API (``apriltag_detector_create``, ``<family>_create``,
    ``apriltag_detector_add_family_bits``) instead of through ``pupil_apriltags.Detector``,
    because that wrapper (1.0.4) (a) casts ``decode_sharpening`` to int (the upstream default
    0.25 becomes 0), (b) always corrects 2 bits (no ``max_hamming``), (c) frees the family
    before the detector in ``__del__`` (a use-after-free that segfaults now and then), and
    (d) builds one Python object per detection. Here the knobs are set as the C library
    declares them, and all detections are read in one pass.

    ``built`` is a :class:`~services.detector.libapriltag.CDetector` already built for this family
    and ``max_hamming`` (the service builds it in a thread during start-up), taken over by
    this instance; None builds one here (~0.24 s for tagStandard41h12, max_hamming 2).

    Not thread-safe: one instance per thread. ``close()`` (or garbage collection) frees it.
    """

    def __init__(
        self,
        family: str = DEFAULT_FAMILY,
        *,
        nthreads: int = 1,
        quad_decimate: float = 2.0,
        quad_sigma: float = 0.0,
        refine_edges: bool = True,
        decode_sharpening: float = 0.25,
        max_hamming: int = 2,
        built: CDetector | None = None,
    ) -> None:
        if family not in FAMILIES:
            raise ValueError(f"unknown tag family {family!r}; expected one of {', '.join(FAMILIES)}")
        c = CDetector(family, max_hamming) if built is None else built
        if (c.family, c.max_hamming) != (family, int(max_hamming)):
            raise ValueError(
                f"C detector built for {c.family} max_hamming {c.max_hamming}, wanted {family} {max_hamming}"
            )
        if c.detector is None:
            raise ValueError("C detector already closed")
        self.family = family
        self._c = c
        lib = c.lib
        self._lib = lib
        self._ptr: Any = ctypes.cast(c.detector, ctypes.POINTER(DetectorKnobs))
        d = self._ptr.contents
        d.nthreads = int(nthreads)
        d.quad_decimate = float(quad_decimate)
        d.quad_sigma = float(quad_sigma)
        d.refine_edges = int(bool(refine_edges))
        d.decode_sharpening = float(decode_sharpening)
        d.debug = 0
        self._detect = lib.apriltag_detector_detect
        self._detect.restype = ctypes.POINTER(ZArray)
        self._destroy = lib.apriltag_detections_destroy
        self._destroy.restype = None
        lib.image_u8_create.restype = ctypes.POINTER(ImageU8)
        lib.image_u8_destroy.restype = None
        self._img: Any = None
        self._buf: NDArray[np.uint8] | None = None
        self._size = (0, 0)

    @property
    def settings(self) -> dict[str, Any]:
        """The knobs as the C detector holds them (read back from its struct)."""
        d = self._ptr.contents
        return {
            "nthreads": d.nthreads,
            "quad_decimate": d.quad_decimate,
            "quad_sigma": d.quad_sigma,
            "refine_edges": bool(d.refine_edges),
            "decode_sharpening": d.decode_sharpening,
        }

    def _image(self, width: int, height: int) -> NDArray[np.uint8]:
        """The C image buffer for this size, reused across frames of the same size."""
        if self._size != (width, height) or self._buf is None:
            self._free_image()
            img = self._lib.image_u8_create(width, height)
            stride = int(img.contents.stride)
            arr_t = ctypes.c_uint8 * (stride * height)
            raw = arr_t.from_address(ctypes.addressof(img.contents.buf.contents))
            self._buf = np.ctypeslib.as_array(raw).reshape(height, stride)
            self._img = img
            self._size = (width, height)
        return self._buf

    def _free_image(self) -> None:
        if self._img is not None:
            self._lib.image_u8_destroy(self._img)
            self._img = None
            self._buf = None
            self._size = (0, 0)

    def close(self) -> None:
        """Free the image buffer, then the detector, then the family (idempotent)."""
        self._free_image()
        self._ptr = None
        self._c.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: the library may be gone
            self.close()

    def detect(self, gray: NDArray[np.uint8]) -> RawDetections:
        """Detect tags in a 2-D uint8 image; coordinates OpenCV-convention (library - 0.5)."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a 2-D uint8 image, got {gray.dtype} of shape {gray.shape}")
        if self._ptr is None:
            raise ValueError("detect() after close()")
        h, w = gray.shape
        buf = self._image(w, h)
        buf[:, :w] = gray
        za = self._detect(self._ptr, self._img)
        try:
            n = int(za.contents.size)
            if n == 0:
                return _empty_raw()
            ptrs = (ctypes.c_void_p * n).from_address(za.contents.data)
            rec = np.frombuffer(b"".join([ctypes.string_at(p, 112) for p in ptrs]), _DET_DTYPE)
        finally:
            self._destroy(za)
        return RawDetections(
            rec["id"].astype(np.int64),
            rec["hamming"].astype(np.int64),
            rec["decision_margin"].astype(np.float64),
            rec["c"] - PIXEL_OFFSET,
            rec["p"] - PIXEL_OFFSET,
        )


def make_detector(config: Config, family: str, built: CDetector | None = None) -> LibDetector:
    """A LibDetector with the knobs of ``config`` (on ``built``, a C detector made beforehand, if given)."""
    return LibDetector(
        family,
        nthreads=config.nthreads,
        quad_decimate=config.quad_decimate,
        quad_sigma=config.quad_sigma,
        refine_edges=config.refine_edges,
        decode_sharpening=config.decode_sharpening,
        max_hamming=config.max_hamming,
        built=built,
    )


def _homographies(xn: F64) -> tuple[F64, ...]:
    """Entries h00..h21 (h22 = 1) of the homographies mapping the unit tag corners to ``xn``.

    Closed form of the square-to-quad map (Heckbert 1989, "Fundamentals of texture mapping",
    section 2.2.3) composed with the affine map from the unit tag corners _UNIT to the unit
    square; each entry is an (N,) array.
    """
    x0, x1, x2, x3 = xn[:, 0, 0], xn[:, 1, 0], xn[:, 2, 0], xn[:, 3, 0]
    y0, y1, y2, y3 = xn[:, 0, 1], xn[:, 1, 1], xn[:, 2, 1], xn[:, 3, 1]
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    a, b, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    # unit square (u, v) = ((X + 1) / 2, (1 - Y) / 2): H_unit = H_sq @ [[.5, 0, .5], [0, -.5, .5], [0, 0, 1]]
    w = 0.5 * (g + h) + 1.0
    return (
        0.5 * a / w,
        -0.5 * b / w,
        (0.5 * (a + b) + c) / w,
        0.5 * d / w,
        -0.5 * e / w,
        (0.5 * (d + e) + f) / w,
        0.5 * g / w,
        -0.5 * h / w,
    )


_FLIP = np.array([1.0, 1.0, -1.0])


def ippe_square(xn: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Both IPPE poses of unit squares (corners _UNIT, half-size 1) from normalized image corners.

    IPPE [1]: the homography H from the tag plane to the normalized image gives, at the tag
    centre, the image point v and the 2x2 Jacobian J; the two rotations consistent with J
    differ by a reflection about the viewing ray (the planar ambiguity). Each translation
    is the linear least-squares fit of the corners given its rotation. Same algebra as
    OpenCV's ``IPPE::PoseSolver::solveCanonicalForm`` / ``computeRotations`` (the tests
    compare with ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)``), vectorised over tags.

    Args:
        xn: (N, 4, 2) ideal normalized image coordinates (distortion removed) of the
            corners in det->p order.

    Returns:
        R: (N, 2, 3, 3) rotations R_CA of the two solutions (not sorted).
        t: (N, 2, 3) translations for a tag of half-size 1 (scale by size/2 for metres).
        ok: (N,) False where the quad is degenerate (results there are meaningless).
    """
    n = xn.shape[0]
    with np.errstate(all="ignore"):
        h00, h01, p, h10, h11, q, h20, h21 = _homographies(xn)
        # Jacobian of the homography at the tag centre
        j00, j01 = h00 - h20 * p, h01 - h21 * p
        j10, j11 = h10 - h20 * q, h11 - h21 * q
        # Rv: rotation taking the z axis onto the ray (p, q, 1) (OpenCV rotateVec2ZAxis, transposed)
        nrm = np.sqrt(p * p + q * q + 1.0)
        ax, ay, az = p / nrm, q / nrm, 1.0 / nrm
        d = 1.0 / (1.0 + az)
        Rv = np.empty((n, 3, 3))
        Rv[:, 0, 0] = rv00 = 1.0 - ax * ax * d
        Rv[:, 0, 1] = rv01 = -ax * ay * d
        Rv[:, 0, 2] = ax
        Rv[:, 1, 0] = rv10 = rv01
        Rv[:, 1, 1] = rv11 = 1.0 - ay * ay * d
        Rv[:, 1, 2] = ay
        Rv[:, 2, 0] = rv20 = -ax
        Rv[:, 2, 1] = rv21 = -ay
        Rv[:, 2, 2] = 1.0 - (ax * ax + ay * ay) * d
        # B = [I | -v] Rv[:, :2]; A = B^-1 J
        b00, b01 = rv00 - p * rv20, rv01 - p * rv21
        b10, b11 = rv10 - q * rv20, rv11 - q * rv21
        dt = 1.0 / (b00 * b11 - b01 * b10)
        a00 = dt * (b11 * j00 - b01 * j10)
        a01 = dt * (b11 * j01 - b01 * j11)
        a10 = dt * (b00 * j10 - b10 * j00)
        a11 = dt * (b00 * j11 - b10 * j01)
        ata00 = a00 * a00 + a01 * a01
        ata01 = a00 * a10 + a01 * a11
        ata11 = a10 * a10 + a11 * a11
        gamma = np.sqrt(0.5 * (ata00 + ata11 + np.sqrt((ata00 - ata11) ** 2 + 4.0 * ata01 * ata01)))
        r00, r01, r10, r11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
        b0 = np.sqrt(np.maximum(0.0, 1.0 - r00 * r00 - r10 * r10))
        b1 = np.sqrt(np.maximum(0.0, 1.0 - r01 * r01 - r11 * r11))
        b1 = np.where(r00 * r01 + r10 * r11 > 0.0, -b1, b1)
        M = np.empty((n, 3, 3))
        M[:, 0, 0], M[:, 0, 1], M[:, 0, 2] = r00, r01, r10 * b1 - b0 * r11
        M[:, 1, 0], M[:, 1, 1], M[:, 1, 2] = r10, r11, b0 * r01 - r00 * b1
        M[:, 2, 0], M[:, 2, 1], M[:, 2, 2] = b0, b1, r00 * r11 - r01 * r10
        # second solution: Rv diag(1, 1, -1) M diag(1, 1, -1) (b0, b1 negated)
        R = np.empty((n, 2, 3, 3))
        R[:, 0] = Rv @ M
        R[:, 1] = ((Rv * _FLIP) @ M) * _FLIP
        # translation: least squares of u (Pz + tz) = Px + tx, v (Pz + tz) = Py + ty over the corners
        P = R[:, :, :, :2] @ _UNIT.T  # (N, 2, 3, 4) rotated corners
        uu = xn[:, None, :, 0]
        vv = xn[:, None, :, 1]
        bx = (uu * P[:, :, 2] - P[:, :, 0]).sum(axis=2)
        by = (vv * P[:, :, 2] - P[:, :, 1]).sum(axis=2)
        bz = -(uu * (uu * P[:, :, 2] - P[:, :, 0]) + vv * (vv * P[:, :, 2] - P[:, :, 1])).sum(axis=2)
        su = xn[:, :, 0].sum(axis=1)[:, None]
        sv = xn[:, :, 1].sum(axis=1)[:, None]
        suv = (xn * xn).sum(axis=(1, 2))[:, None]
        # normal equations [[4, 0, -su], [0, 4, -sv], [-su, -sv, suv]] t = (bx, by, bz), by elimination
        tz = (bz + (su * bx + sv * by) / 4.0) / (suv - (su * su + sv * sv) / 4.0)
        t = np.stack([(bx + su * tz) / 4.0, (by + sv * tz) / 4.0, tz], axis=2)
        ok = np.isfinite(R).all(axis=(1, 2, 3)) & np.isfinite(t).all(axis=(1, 2)) & (gamma > 1e-12)
        ok &= (t[:, :, 2] > 0.0).all(axis=1)
    return R, t, ok


def rot_to_quat_batch(R: F64) -> F64:
    """Quaternions [w, x, y, z] (w >= 0) of rotation matrices (..., 3, 3), Shepperd's method.

    Picks, per matrix, the largest of 4w², 4x², 4y², 4z² to divide by (S. W. Shepperd,
    "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978), so it stays
    accurate near 180° (where the trace method loses the signs). Vectorised; equals
    tagvio.geometry.rot_to_quat per matrix.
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


def refine_poses(R: F64, t: F64, obj: F64, obs: F64, K: F64, iters: int = 2) -> tuple[F64, F64, F64]:
    """Gauss-Newton refinement of poses on the pixel reprojection error, vectorised over poses.

    IPPE's rotation comes from the homography's Jacobian at the tag centre; it is close to,
    not at, the reprojection-error minimum (near a frontal view its tilt can be several
    degrees short). A few Gauss-Newton steps (left perturbation R <- exp([w]x) R,
    t <- t + dt; Levenberg damping 1e-9 relative) bring each solution to its local
    minimum, as the library's orthogonal iteration or cv2.SOLVEPNP_ITERATIVE would.

    Args:
        R: (M, 3, 3) rotations R_CA.
        t: (M, 3) translations, m.
        obj: (M, 4, 3) or (4, 3) object points in the tag frame, m.
        obs: (M, 4, 2) observed undistorted pixels.
        K: (3, 3) intrinsics.
        iters: Gauss-Newton iterations (0 = none).

    Returns:
        R, t refined, and (M,) RMS corner distance in px after refinement.
    """
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    m = R.shape[0]
    ou, ov = obs[:, :, 0], obs[:, :, 1]
    for it in range(iters + 1):
        a = obj @ R.transpose(0, 2, 1)  # (M, 4, 3) rotated corners R X
        P = a + t[:, None, :]
        iz = 1.0 / P[:, :, 2]
        x = P[:, :, 0] * iz
        y = P[:, :, 1] * iz
        ru = fx * x + s * y + cx - ou
        rv = fy * y + cy - ov
        if it == iters:
            return R, t, np.sqrt((ru * ru + rv * rv).mean(axis=1))
        # gradients of u and v w.r.t. P; w.r.t. the rotation (left perturbation) a x g
        gu0, gu1, gu2 = fx * iz, s * iz, -(fx * x + s * y) * iz
        gv1, gv2 = fy * iz, -fy * y * iz
        a0, a1, a2 = a[:, :, 0], a[:, :, 1], a[:, :, 2]
        J = np.empty((m, 4, 2, 6))
        J[:, :, 0, 0] = a1 * gu2 - a2 * gu1
        J[:, :, 0, 1] = a2 * gu0 - a0 * gu2
        J[:, :, 0, 2] = a0 * gu1 - a1 * gu0
        J[:, :, 0, 3] = gu0
        J[:, :, 0, 4] = gu1
        J[:, :, 0, 5] = gu2
        J[:, :, 1, 0] = a1 * gv2 - a2 * gv1
        J[:, :, 1, 1] = -a0 * gv2
        J[:, :, 1, 2] = a0 * gv1
        J[:, :, 1, 3] = 0.0
        J[:, :, 1, 4] = gv1
        J[:, :, 1, 5] = gv2
        J = J.reshape(m, 8, 6)
        r = np.stack([ru, rv], axis=2).reshape(m, 8, 1)
        Jt = J.transpose(0, 2, 1)
        JtJ = Jt @ J
        JtJ += np.eye(6) * (1e-9 * np.trace(JtJ, axis1=1, axis2=2))[:, None, None]
        delta = -np.linalg.solve(JtJ, Jt @ r)[:, :, 0]
        w = delta[:, :3]
        th = np.sqrt((w * w).sum(axis=1))
        k = w / np.where(th > 0.0, th, 1.0)[:, None]
        Kx = np.zeros((m, 3, 3))
        Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
        Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
        dR = np.eye(3) + np.sin(th)[:, None, None] * Kx + (1.0 - np.cos(th))[:, None, None] * (Kx @ Kx)
        R = dR @ R
        t = t + delta[:, 3:]
    raise AssertionError("unreachable")


@dataclass
class DetectorStats:
    """Running counters of one core (the service mirrors them into Health)."""

    frames: int = 0
    tags: int = 0
    unknown_ids: int = 0
    low_margin: int = 0
    pose_failed: int = 0
    undistort_failed: int = 0
    camera_size_mismatch: int = 0
    by_id_unknown: dict[int, int] = field(default_factory=dict)


class DetectorCore:
    """Frames in, tagvio.Detections/1 dicts out; see the module docstring for the pipeline.

    Stable API (the lockstep experiment calls it directly):

    - ``DetectorCore(config, tag_map=None, camera=None, *, source="detector", built=None)``
    - ``detect(image, *, stamp_ns, seq=0, frame_seq=None, camera_name=None) -> dict``
    - ``set_camera(camera)`` / ``set_map(tag_map)`` between frames
    - ``family``, ``stats`` (:class:`DetectorStats`)

    Without a map every id is kept and sized ``config.tag_size`` (0 = no poses); without a
    camera (or when the image size differs from the camera's) the undistorted corners equal
    the raw ones and no poses are computed: a pose is never made from a wrong calibration.
    ``built``: the C detector of ``config.family_for(tag_map)`` made beforehand (the service
    builds it in a thread while it starts); None builds it here.
    """

    def __init__(
        self,
        config: Config | None = None,
        tag_map: TagMap | None = None,
        camera: CameraModel | None = None,
        *,
        source: str = "detector",
        built: CDetector | None = None,
    ) -> None:
        self.config = config or Config()
        self.family = self.config.family_for(tag_map)
        self.source = source
        self.stats = DetectorStats()
        self._lib = make_detector(self.config, self.family, built)
        self.tag_map: TagMap | None = None
        self._sizes: dict[int, float] = {}
        self.set_map(tag_map)
        self.camera: CameraModel | None = None
        self.set_camera(camera)

    def set_map(self, tag_map: TagMap | None) -> None:
        """Use this map from the next frame on (ids outside it are dropped; sizes from it)."""
        self.tag_map = tag_map
        self._sizes = {} if tag_map is None else {t.id: t.size for t in tag_map}

    def set_camera(self, camera: CameraModel | None) -> None:
        """Use this calibration from the next frame on (None: no undistortion, no poses)."""
        self.camera = camera

    def close(self) -> None:
        """Free the C detector now (also done when the core is garbage-collected)."""
        self._lib.close()

    def detect_raw(self, image: NDArray[np.uint8]) -> RawDetections:
        """The library's detections (OpenCV-convention pixels), no map filter, no poses."""
        return self._lib.detect(image)

    def detect(
        self,
        image: NDArray[np.uint8],
        *,
        stamp_ns: int,
        seq: int = 0,
        frame_seq: int | None = None,
        camera_name: str | None = None,
    ) -> dict[str, Any]:
        """Detect tags in a grey uint8 image and return a tagvio.Detections/1 message.

        Args:
            image: (H, W) uint8 grey image.
            stamp_ns: capture time of the frame (copied to the message).
            seq: sequence number of this Detections message.
            frame_seq: the Frame's seq, if any.
            camera_name: camera of the frame (default: the camera model's name, or "camera").

        Returns:
            The message dict; tags sorted by id; ``unknown_ids`` = decoded ids not in the map.
        """
        t0 = time.perf_counter()
        raw = self._lib.detect(image)
        h, w = image.shape[:2]
        return self.assemble(
            raw,
            width=w,
            height=h,
            stamp_ns=stamp_ns,
            seq=seq,
            frame_seq=frame_seq,
            camera_name=camera_name,
            t0=t0,
        )

    def assemble(
        self,
        raw: RawDetections,
        *,
        width: int,
        height: int,
        stamp_ns: int,
        seq: int = 0,
        frame_seq: int | None = None,
        camera_name: str | None = None,
        t0: float | None = None,
    ) -> dict[str, Any]:
        """The Detections message of library detections ``raw`` (map filter, undistortion, poses).

        ``detect`` = the library call + this; exposed so that detections from elsewhere
        (a recording, a test) go through the same path. ``t0`` (perf_counter) starts the
        ``detector_ms`` clock (default: now).
        """
        if t0 is None:
            t0 = time.perf_counter()
        cfg = self.config
        w, h = width, height
        ids = raw.ids
        n_all = len(ids)
        unknown: list[int] = []
        keep = np.ones(n_all, dtype=bool)
        sizes = np.full(n_all, cfg.tag_size)
        if n_all and self.tag_map is not None:
            get = self._sizes.get
            for i, tid in enumerate(ids.tolist()):
                s = get(tid)
                if s is None:
                    keep[i] = False
                    unknown.append(tid)
                else:
                    sizes[i] = s
        if n_all and cfg.min_decision_margin > 0.0:
            low = raw.decision_margin < cfg.min_decision_margin
            self.stats.low_margin += int(np.count_nonzero(low & keep))
            keep &= ~low
        if not keep.all():
            raw = RawDetections(*(a[keep] for a in raw))
            sizes = sizes[keep]
        order = np.argsort(raw.ids, kind="stable")
        if len(order) > 1 and np.any(order != np.arange(len(order))):
            raw = RawDetections(*(a[order] for a in raw))
            sizes = sizes[order]
        n = len(raw.ids)

        cam = self.camera
        if cam is not None and (cam.width, cam.height) != (w, h):
            self.stats.camera_size_mismatch += 1
            cam = None
        corners = raw.corners
        undist = corners
        poses_ok = np.zeros(n, dtype=bool)
        pose_out: dict[int, tuple[list[dict[str, Any]], float]] = {}
        if n and cam is not None:
            flat = corners.reshape(-1, 2)
            if cam.has_distortion or cam.model == "equidistant":
                xn = cam.normalize(flat)
            else:
                xn = (flat - cam.K[:2, 2]) / np.array([cam.fx, cam.fy])
                if cam.K[0, 1] != 0.0:
                    xn[:, 0] -= cam.K[0, 1] * xn[:, 1] / cam.fx
            undist_flat = np.empty_like(xn)
            undist_flat[:, 0] = xn[:, 0] * cam.fx + xn[:, 1] * cam.K[0, 1] + cam.cx
            undist_flat[:, 1] = xn[:, 1] * cam.fy + cam.cy
            undist = undist_flat.reshape(n, 4, 2)
            bad = ~np.isfinite(undist).all(axis=(1, 2))  # outside the model's valid field
            if bad.any():
                undist = np.where(bad[:, None, None], corners, undist)
                self.stats.undistort_failed += int(bad.sum())
            if cfg.poses:
                sized = (sizes > 0.0) & ~bad
                if sized.any():
                    poses_ok, pose_out = self._poses(xn.reshape(n, 4, 2), undist, sizes, sized, cam)
        # --- the message ---------------------------------------------------------------
        ids_l = raw.ids.tolist()
        ham_l = raw.hamming.tolist()
        dm_l = raw.decision_margin.tolist()
        cen_l = raw.centers.tolist()
        cor_l = corners.tolist()
        und_l = undist.tolist()
        size_l = sizes.tolist()
        fam = self.family
        tags = []
        for i in range(n):
            tag: dict[str, Any] = {
                "id": ids_l[i],
                "hamming": ham_l[i],
                "decision_margin": dm_l[i],
                "center_px": cen_l[i],
                "corners_px": cor_l[i],
                "corners_undist_px": und_l[i],
                "family": fam,
            }
            if size_l[i] > 0.0:
                tag["size_m"] = size_l[i]
            if poses_ok[i]:
                tag["poses"], tag["ambiguity_ratio"] = pose_out[i]
            tags.append(tag)
        self.stats.frames += 1
        self.stats.tags += n
        if unknown:
            self.stats.unknown_ids += len(unknown)
            for tid in unknown:
                self.stats.by_id_unknown[tid] = self.stats.by_id_unknown.get(tid, 0) + 1
        msg: dict[str, Any] = {
            "schema": "tagvio.Detections/1",
            "stamp_ns": int(stamp_ns),
            "seq": int(seq),
            "source": self.source,
            "camera": camera_name or (self.camera.name if self.camera is not None else "camera"),
            "family": fam,
            "tags": tags,
            "width": int(w),
            "height": int(h),
            "unknown_ids": sorted(unknown),
        }
        if frame_seq is not None:
            msg["frame_seq"] = int(frame_seq)
        msg["detector_ms"] = (time.perf_counter() - t0) * 1e3
        return msg

    def _poses(
        self,
        xn: F64,
        undist: F64,
        sizes: F64,
        sized: NDArray[np.bool_],
        cam: CameraModel,
    ) -> tuple[NDArray[np.bool_], dict[int, tuple[list[dict[str, Any]], float]]]:
        """Both IPPE poses (best first) of the sized tags; index -> (poses, ambiguity_ratio)."""
        idx = np.flatnonzero(sized)
        every = len(idx) == len(sized)
        R, t, ok = ippe_square(xn if every else xn[idx])
        obs = undist if every else undist[idx]
        mm = len(idx)
        with np.errstate(all="ignore"):
            if not ok.all():  # degenerate quads: any finite start, dropped below
                R = np.where(ok[:, None, None, None], R, np.eye(3))
                t = np.where(ok[:, None, None], t, np.array([0.0, 0.0, 1.0]))
            # both solutions of every tag as one batch of 2M poses, refined as tags of half-size 1
            # (the projection of a tag of half-size h at t equals that of a unit tag at t / h)
            try:
                Rr, tr, err = refine_poses(
                    R.reshape(-1, 3, 3),
                    t.reshape(-1, 3),
                    _UNIT3,
                    np.repeat(obs, 2, axis=0),
                    cam.K,
                    self.config.refine_iters,
                )
            except np.linalg.LinAlgError:  # a singular normal matrix: no poses this frame, corners still out
                self.stats.pose_failed += mm
                return np.zeros(len(sized), dtype=bool), {}
            q_l = rot_to_quat_batch(Rr).reshape(mm, 2, 4).tolist()
        t = tr.reshape(mm, 2, 3) * (sizes[idx] / 2.0)[:, None, None]
        err = err.reshape(mm, 2)
        ok &= (t[:, :, 2] > 0.0).all(axis=1) & np.isfinite(err).all(axis=1)
        t_l = t.tolist()
        e_l = err.tolist()
        floor = self.config.ambiguity_floor_px
        out_ok = np.zeros(len(sized), dtype=bool)
        out: dict[int, tuple[list[dict[str, Any]], float]] = {}
        ok_l = ok.tolist()
        for j, i in enumerate(idx.tolist()):
            if not ok_l[j]:
                self.stats.pose_failed += 1
                continue
            e0, e1 = e_l[j]
            b, a = (1, 0) if e1 < e0 else (0, 1)  # best first
            eb, ea = e_l[j][b], e_l[j][a]
            fb, fa = max(eb, floor), max(ea, floor)
            out[i] = (
                [
                    {"p": t_l[j][b], "q": q_l[j][b], "reproj_err_px": eb},
                    {"p": t_l[j][a], "q": q_l[j][a], "reproj_err_px": ea},
                ],
                fb / fa if fa > 0.0 else 1.0,
            )
            out_ok[i] = True
        return out_ok, out
