"""Where the AprilTag 3 C library bundled with pupil-apriltags is, and the C structs we read.

Both users (tagvio.tagfamily for tag bitmaps, the detector for detection) call the library
through ctypes directly. Neither imports pupil_apriltags: importing it costs ~30-50 ms
(mostly ``importlib.metadata`` for its version string) at every service start, and its
ctypes classes are private. Each user opens its own ``ctypes.CDLL`` handle, because each
sets its own ``restype`` on functions such as ``<family>_create``.
"""

from __future__ import annotations

import ctypes
import importlib.util
from functools import cache
from pathlib import Path

from tagvio.errors import TagvioError

__all__ = ["ApriltagFamily", "ImageU8", "library_path"]


@cache
def library_path() -> str:
    """The libapriltag shared library bundled with pupil-apriltags (the package is not imported)."""
    spec = importlib.util.find_spec("pupil_apriltags")
    if spec is None or spec.origin is None:
        raise TagvioError("pupil-apriltags is not installed: no libapriltag")
    base = Path(spec.origin).resolve().parent
    for sub in ("lib64", "lib"):
        hits = sorted((base / sub).glob("libapriltag*.so*")) + sorted((base / sub).glob("libapriltag*.dylib"))
        if hits:
            return str(hits[0])
    raise TagvioError(f"libapriltag not found beside {base} (is pupil-apriltags installed?)")


class ImageU8(ctypes.Structure):
    """``image_u8_t`` (common/image_u8.h)."""

    _fields_ = [
        ("width", ctypes.c_int32),
        ("height", ctypes.c_int32),
        ("stride", ctypes.c_int32),
        ("buf", ctypes.POINTER(ctypes.c_uint8)),
    ]


class ApriltagFamily(ctypes.Structure):
    """The leading fields of ``apriltag_family_t`` (apriltag.h), up to its name."""

    _fields_ = [
        ("ncodes", ctypes.c_uint32),
        ("codes", ctypes.POINTER(ctypes.c_uint64)),
        ("width_at_border", ctypes.c_int),
        ("total_width", ctypes.c_int),
        ("reversed_border", ctypes.c_bool),
        ("nbits", ctypes.c_uint32),
        ("bit_x", ctypes.POINTER(ctypes.c_uint32)),
        ("bit_y", ctypes.POINTER(ctypes.c_uint32)),
        ("h", ctypes.c_int32),
        ("name", ctypes.c_char_p),
    ]
