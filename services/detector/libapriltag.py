"""The C detector of one tag family (libapriltag, bundled with pupil-apriltags), buildable in a thread.

The slowest step of the detector's start-up is ``apriltag_detector_add_family_bits``: it
builds the family's quick-decode table (~0.24 s for tagStandard41h12 with max_hamming 2 on
a quiet machine; max_hamming 3 takes hundreds of MB). A ctypes call releases the GIL, so
the service starts that build in a thread (:class:`Building`) as soon as it knows the
family and max_hamming, and imports cv2 / pupil-apriltags / zenoh, opens the bus and asks
for the CameraInfo meanwhile. That is why this module imports neither of those: it finds
the library through :mod:`tagvio.apriltag_c`, which does not import pupil_apriltags either.
:class:`services.detector.core.LibDetector` wraps the handles.
"""

from __future__ import annotations

import ctypes
import threading

from tagvio.apriltag_c import library_path

__all__ = ["Building", "CDetector", "DetectorKnobs", "ZArray"]


class DetectorKnobs(ctypes.Structure):
    """The leading fields of ``apriltag_detector_t`` (apriltag.h): the knobs LibDetector sets."""

    _fields_ = [
        ("nthreads", ctypes.c_int),
        ("quad_decimate", ctypes.c_float),
        ("quad_sigma", ctypes.c_float),
        ("refine_edges", ctypes.c_int),
        ("decode_sharpening", ctypes.c_double),
        ("debug", ctypes.c_int),
    ]


class ZArray(ctypes.Structure):
    """``zarray_t`` (common/zarray.h): the list of detections."""

    _fields_ = [
        ("el_sz", ctypes.c_size_t),
        ("size", ctypes.c_int),
        ("alloc", ctypes.c_int),
        ("data", ctypes.c_void_p),
    ]


class CDetector:
    """An ``apriltag_detector_t`` with one family added (its decode table built); owns both.

    The detector's knobs keep the library defaults here: :class:`~services.detector.core.LibDetector`
    sets them. ``close()`` frees the detector, then the family (the detector uses the family).
    """

    def __init__(self, family: str, max_hamming: int) -> None:
        lib = ctypes.CDLL(library_path())
        create = getattr(lib, f"{family}_create", None)
        if create is None:
            raise ValueError(f"libapriltag has no tag family {family!r}")
        self.family = family
        self.max_hamming = int(max_hamming)
        self.lib = lib
        create.restype = ctypes.c_void_p
        self._family_destroy = getattr(lib, f"{family}_destroy")
        self._family_destroy.argtypes = [ctypes.c_void_p]
        self._family_destroy.restype = None
        lib.apriltag_detector_create.restype = ctypes.c_void_p
        lib.apriltag_detector_add_family_bits.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        lib.apriltag_detector_add_family_bits.restype = None
        lib.apriltag_detector_destroy.argtypes = [ctypes.c_void_p]
        lib.apriltag_detector_destroy.restype = None
        self.detector: int | None = lib.apriltag_detector_create()
        self.family_ptr: int = create()
        lib.apriltag_detector_add_family_bits(self.detector, self.family_ptr, self.max_hamming)

    def close(self) -> None:
        """Free the detector, then the family (idempotent)."""
        if self.detector is None:
            return
        self.lib.apriltag_detector_destroy(self.detector)
        self.detector = None
        self._family_destroy(self.family_ptr)


class Building:
    """A :class:`CDetector` being built in a daemon thread from construction on.

    ``result()`` waits for it and re-raises the build's exception, if any. A result never
    taken is not freed (the process is exiting on an error then).
    """

    def __init__(self, family: str, max_hamming: int) -> None:
        self.family = family
        self.max_hamming = int(max_hamming)
        self._value: CDetector | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._build, name="detector-build", daemon=True)
        self._thread.start()

    def _build(self) -> None:
        try:
            self._value = CDetector(self.family, self.max_hamming)
        except BaseException as err:  # handed to result(): the caller's thread reports it
            self._error = err

    def result(self) -> CDetector:
        """The built detector (waits for the thread); raises what the build raised."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        assert self._value is not None
        return self._value
