"""AprilTag family tables and tag bitmaps, straight from the bundled libapriltag.

pupil-apriltags ships the AprilTag 3 C library; its ``<family>_create`` constructors and
``apriltag_to_image`` give every tag's bitmap, so no code is ever typed by hand.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.apriltag_c import ApriltagFamily, ImageU8, library_path
from tagvio.errors import TagvioError

FAMILIES: tuple[str, ...] = (
    "tag16h5",
    "tag25h9",
    "tag36h11",
    "tagCircle21h7",
    "tagCircle49h12",
    "tagCustom48h12",
    "tagStandard41h12",
    "tagStandard52h13",
)
DEFAULT_FAMILY = "tagStandard41h12"


@dataclass(frozen=True)
class FamilyInfo:
    """Size facts of a family: tag size (black border edge) = width_at_border / total_width of print."""

    name: str
    ncodes: int
    width_at_border: int
    total_width: int
    reversed_border: bool

    @property
    def border_fraction(self) -> float:
        """Black-border edge over printed width (5/9 for tagStandard41h12)."""
        return self.width_at_border / self.total_width


@cache
def _lib() -> ctypes.CDLL:
    lib = ctypes.CDLL(library_path())
    lib.apriltag_to_image.restype = ctypes.POINTER(ImageU8)
    lib.image_u8_destroy.argtypes = [ctypes.POINTER(ImageU8)]
    return lib


@cache
def _family_ptr(name: str) -> Any:
    if name not in FAMILIES:
        raise TagvioError(f"unknown tag family {name!r}; known: {', '.join(FAMILIES)}")
    create = getattr(_lib(), f"{name}_create")
    create.restype = ctypes.POINTER(ApriltagFamily)
    return create()


def family_info(name: str) -> FamilyInfo:
    """Facts of a family from the C library's table (raises TagvioError for an unknown name)."""
    fam = _family_ptr(name).contents
    return FamilyInfo(
        name=name,
        ncodes=int(fam.ncodes),
        width_at_border=int(fam.width_at_border),
        total_width=int(fam.total_width),
        reversed_border=bool(fam.reversed_border),
    )


@cache
def tag_bitmap(name: str, tag_id: int) -> NDArray[np.uint8]:
    """The printed tag as a total_width x total_width uint8 image (0 black, 255 white).

    Row 0 is the top of the tag and column 0 its left: the image is laid out in the tag
    frame (x right = columns, y down = rows), so a camera looking along the tag's +z sees
    it unmirrored. Cached and read-only. Detecting the classic families works; drawing them
    is refused (TagvioError), see below.
    """
    info = family_info(name)
    if not info.reversed_border:
        raise TagvioError(
            f"{name}: no bitmap for the classic families (tag16h5, tag25h9, tag36h11): the bundled "
            "libapriltag draws them wrongly (the reference detector decodes none of them); maps to "
            "render or print use the AprilTag 3 families (tagStandard41h12, ...)"
        )
    if not 0 <= tag_id < info.ncodes:
        raise TagvioError(f"tag id {tag_id} outside family {name} (0..{info.ncodes - 1})")
    lib = _lib()
    img = lib.apriltag_to_image(_family_ptr(name), ctypes.c_int(tag_id))
    try:
        h, w, stride = img.contents.height, img.contents.width, img.contents.stride
        buf = np.ctypeslib.as_array(img.contents.buf, shape=(h * stride,))
        out = buf.reshape(h, stride)[:, :w].copy()
    finally:
        lib.image_u8_destroy(img)
    out.setflags(write=False)
    return out
