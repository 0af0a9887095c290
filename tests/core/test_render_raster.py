"""raster.draw_tag: large tags stay sharp (magnified texture), small ones average (mip levels)."""

from __future__ import annotations

import numpy as np
import pupil_apriltags

from tagvio.raster import draw_tag, texels_per_cell


def _draw(cell_px: float, tag_id: int = 7) -> np.ndarray:
    """Tag tagStandard41h12 axis-aligned, printed width 9 cells, centred in a canvas."""
    size = 5 * cell_px  # tag size (black border edge) in pixels
    n = int(9 * cell_px + 40)
    H = np.array([[size, 0.0, n / 2 - 0.5], [0.0, size, n / 2 - 0.5], [0.0, 0.0, 1.0]])
    canvas = np.ones((n, n), dtype=np.float32)
    draw_tag(canvas, "tagStandard41h12", tag_id, H)
    return canvas


def test_texels_per_cell_levels() -> None:
    assert texels_per_cell(16.0) == 16
    assert texels_per_cell(50.0) == 64
    assert texels_per_cell(1000.0) == 128
    assert texels_per_cell(4.0) == 8  # texels no smaller than half a pixel
    assert texels_per_cell(0.5) == 1


def test_large_tag_edges_are_one_pixel_ramps() -> None:
    """At 60 px per cell, the outer black border edge goes from white to black within 2 px."""
    img = _draw(60.0)
    row = img[img.shape[0] // 2]
    grey = np.count_nonzero((row > 0.05) & (row < 0.95))
    # the row crosses the black border twice (and inner cell edges): each crossing <= 2 px
    edges = np.count_nonzero(np.abs(np.diff((row > 0.5).astype(int))))
    assert grey <= 2 * edges
    det = pupil_apriltags.Detector(families="tagStandard41h12")
    found = det.detect(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8))
    assert [d.tag_id for d in found] == [7]


def test_small_tag_averages_to_mean_grey() -> None:
    """At 0.3 px per cell the whole tag is a few grey pixels near its mean reflectance."""
    img = _draw(0.3)
    inner = img[img != 1.0]
    assert inner.size > 0
    assert inner.min() > 0.2  # no cell survives as solid black: the texture was averaged
