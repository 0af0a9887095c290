"""Tag families from the bundled C library: sizes, bitmaps the reference detector decodes."""

from __future__ import annotations

import cv2
import numpy as np
import pupil_apriltags
import pytest
from conftest import modules_imported

from tagvio.errors import TagvioError
from tagvio.tagfamily import family_info, tag_bitmap


def test_family_facts_of_tagstandard41h12() -> None:
    """AprilTag 3's published layout: 2115 codes, 9x9 cells, black border 5 cells wide, reversed."""
    info = family_info("tagStandard41h12")
    assert (info.ncodes, info.width_at_border, info.total_width, info.reversed_border) == (2115, 5, 9, True)
    assert info.border_fraction == pytest.approx(5 / 9)


@pytest.mark.parametrize(
    "family, tag_id",
    [("tagStandard41h12", 0), ("tagStandard41h12", 1234), ("tagStandard52h13", 7), ("tagCircle21h7", 3)],
)
def test_bitmap_is_decoded_by_the_reference_detector(family: str, tag_id: int) -> None:
    """The bitmap, scaled up on a white page, is found by pupil-apriltags with its id."""
    bmp = tag_bitmap(family, tag_id)
    assert bmp.shape == (family_info(family).total_width,) * 2 and not bmp.flags.writeable
    page = np.full((400, 400), 255, np.uint8)
    big = cv2.resize(bmp, (20 * bmp.shape[1], 20 * bmp.shape[0]), interpolation=cv2.INTER_NEAREST)
    page[100 : 100 + big.shape[0], 100 : 100 + big.shape[1]] = big
    found = pupil_apriltags.Detector(families=family).detect(page)
    assert [d.tag_id for d in found] == [tag_id]


def test_unknown_family_and_id_out_of_range_are_refused() -> None:
    with pytest.raises(TagvioError, match="unknown tag family"):
        family_info("tag99h1")
    with pytest.raises(TagvioError, match="outside family"):
        tag_bitmap("tagStandard41h12", 2115)
    for classic in ("tag16h5", "tag25h9", "tag36h11"):  # the C library draws these wrongly
        with pytest.raises(TagvioError, match="classic families"):
            tag_bitmap(classic, 3)


def test_bitmaps_do_not_import_pupil_apriltags() -> None:
    """The library is found and called without importing the package (~30-50 ms at each start)."""
    code = "from tagvio.tagfamily import tag_bitmap\ntag_bitmap('tagStandard41h12', 3)"
    assert modules_imported(code, ["pupil_apriltags"]) == []
