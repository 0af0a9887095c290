"""Drawing tag bitmaps into images through a homography, anti-aliased.

One primitive serves the printable map (an orthographic view) and the synthetic camera
(a perspective view of each tag): ``draw_tag`` maps tag-plane coordinates (x right, y
down, in units of the tag size, centre at 0) to pixels with a 3x3 homography and warps
the bitmap into the canvas. A texel smaller than a pixel is averaged (the bitmap is taken
from a mip level close to the on-screen size), so a far tag blurs instead of aliasing
into another code; a tag drawn larger than 16 pixels per cell is warped from a magnified
bitmap (up to 128 texels per cell) so its edges stay sharp.
"""

from __future__ import annotations

from functools import cache, lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from tagvio.tagfamily import family_info, tag_bitmap

_UPSCALE = 16
"""Texels per bitmap cell at mip level 0: edges blur over 1/16 of a cell at most."""


_LEVEL = {_UPSCALE >> i: i for i in range(5)}
_MAX_MAGNIFIED = 128
"""Most texels per cell used when a tag is drawn large (the printable map, close views)."""


@cache
def tag_texture(family: str, tag_id: int, level: int = 0) -> NDArray[np.float32]:
    """The tag bitmap as float32 [0, 1] with ``_UPSCALE >> level`` texels per cell (min 1)."""
    return _texture(family, tag_id, max(1, _UPSCALE >> level))


@lru_cache(maxsize=32)
def _magnified_texture(family: str, tag_id: int, k: int) -> NDArray[np.float32]:
    return _texture(family, tag_id, k)


def _texture(family: str, tag_id: int, k: int) -> NDArray[np.float32]:
    cells = tag_bitmap(family, tag_id).astype(np.float32) / 255.0
    tex = np.kron(cells, np.ones((k, k), dtype=np.float32))
    tex.setflags(write=False)
    return tex


def texels_per_cell(cell_px: float) -> int:
    """Texels per bitmap cell to warp from when a cell covers ``cell_px`` output pixels.

    Minification (cell_px < 16) picks a mip level of the 16-texel texture whose texels
    are not smaller than half a pixel, so bilinear sampling averages instead of aliasing.
    Magnification picks the next power of two >= cell_px (at most 128), so a cell edge
    stays a one-pixel ramp instead of being smeared by bilinear upsampling.
    """
    if cell_px > _UPSCALE:
        k = _UPSCALE
        while k < cell_px and k < _MAX_MAGNIFIED:
            k *= 2
        return k
    level = 0
    while level < 4 and (_UPSCALE >> level) > 1 and cell_px < (_UPSCALE >> (level + 1)):
        level += 1
    return max(1, _UPSCALE >> level)


def texture_to_tag(family: str, texels: int) -> NDArray[np.float64]:
    """Homography from texel coordinates (pixel centres at integer + 0.5) to the tag plane.

    Tag plane units: the tag size s = the black-border edge = 1, centre at 0; the printed
    bitmap spans ±total/(2·border) (±0.9 for tagStandard41h12).
    """
    info = family_info(family)
    half = info.total_width / (2.0 * info.width_at_border)
    scale = 2.0 * half / texels
    return np.array([[scale, 0.0, -half], [0.0, scale, -half], [0.0, 0.0, 1.0]])


def _footprint(
    family: str, H_px_tag: NDArray[np.float64], shape: tuple[int, ...]
) -> tuple[tuple[int, int, int, int], int, NDArray[np.float64]] | None:
    """What ``draw_tag`` covers and samples, shared by the warp and the separable path.

    Returns its pixel box (x0, y0, x1, y1) clipped to ``shape``, the texels per cell k of
    the texture level it samples, and M: texel (OpenCV centres) -> box pixel. None when
    the tag is behind the view or off the canvas.
    """
    info = family_info(family)
    half = info.total_width / (2.0 * info.width_at_border)
    outline = np.array(
        [[-half, -half, 1], [half, -half, 1], [half, half, 1], [-half, half, 1]], dtype=np.float64
    )
    px = outline @ H_px_tag.T
    if np.any(px[:, 2] <= 1e-9):
        return None
    px = px[:, :2] / px[:, 2:]
    h, w = shape[:2]
    x0 = int(np.floor(px[:, 0].min())) - 1
    y0 = int(np.floor(px[:, 1].min())) - 1
    x1 = int(np.ceil(px[:, 0].max())) + 1
    y1 = int(np.ceil(px[:, 1].max())) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return None
    edge_px = float(np.max(np.linalg.norm(np.roll(px, -1, axis=0) - px, axis=1)))
    k = texels_per_cell(edge_px / info.total_width)
    A = texture_to_tag(family, info.total_width * k)
    # warpPerspective puts texel and pixel centres at integers; texture_to_tag has texel
    # centres at +0.5, hence shift_src. The destination is already OpenCV-convention.
    shift_src = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    shift_dst = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    return (x0, y0, x1, y1), k, shift_dst @ H_px_tag @ A @ shift_src


def draw_tag(
    canvas: NDArray[np.float32],
    family: str,
    tag_id: int,
    H_px_tag: NDArray[np.float64],
) -> None:
    """Draw one tag into ``canvas`` (float32, H x W, values 0..1) in place.

    ``H_px_tag`` maps tag-plane points (x, y, 1) in units of the tag size to pixel
    coordinates in OpenCV's convention: the centre of pixel (row i, column j) is (j, i).
    (The AprilTag C library reports coordinates 0.5 px larger: its pixel centres are at
    +0.5; the detector core converts.)
    """
    fp = _footprint(family, H_px_tag, canvas.shape)
    if fp is None:
        return
    (x0, y0, x1, y1), k, M = fp
    tex = _magnified_texture(family, tag_id, k) if k > _UPSCALE else tag_texture(family, tag_id, _LEVEL[k])
    size = (x1 - x0, y1 - y0)
    # premultiplied alpha: the warped texture (border 0) already carries its coverage
    lin, const = cv2.INTER_LINEAR, cv2.BORDER_CONSTANT
    patch = cv2.warpPerspective(tex, M, size, flags=lin, borderMode=const, borderValue=0.0)
    cover = cv2.warpPerspective(np.ones_like(tex), M, size, flags=lin, borderMode=const, borderValue=0.0)
    region = canvas[y0:y1, x0:x1]
    region *= 1.0 - cover
    region += patch


def is_axis_aligned(H_px_tag: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether each homography (..., 3, 3) is a positive scale per axis and a shift.

    Such a tag can be drawn by ``separable_weights``. Off-diagonal terms below 1e-12 of
    the scale count as zero: they move a pixel by less than 1e-9 px, but appear when a
    plane's frame is the inverse of one of its tags' poses.
    """
    H = np.asarray(H_px_tag, dtype=np.float64)
    tol = 1e-12 * np.maximum(np.abs(H[..., 0, 0]), np.abs(H[..., 1, 1]))
    return np.asarray(
        (H[..., 0, 0] > 0)
        & (H[..., 1, 1] > 0)
        & (np.abs(H[..., 0, 1]) <= tol)
        & (np.abs(H[..., 1, 0]) <= tol)
        & (np.abs(H[..., 2, :2]).max(axis=-1) <= 1e-15)
        & (np.abs(H[..., 2, 2] - 1.0) <= 1e-15)
    )


def separable_weights(
    family: str, H_px_tag: NDArray[np.float64], shape: tuple[int, int]
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """``draw_tag`` of an axis-aligned tag (``is_axis_aligned``) as two 1-D weight matrices.

    Why: for a scale-and-shift homography the bilinear warp is separable, and the texture
    is constant over each bitmap cell, so the warp reduces to weights of the n x n cells
    (n = total_width): with Wy (h, n), Wx (w, n) returned here, the bitmap B (n x n, 0..1)
    and the coverage C = (Wy 1)(Wx 1)^T,

        draw_tag(canvas, family, id, H)  ==  canvas * (1 - C) + Wy B Wx^T

    to float rounding: the same texture level, sample positions, zero border and pixel
    box as the warp. A pixel whose two bilinear texels lie in one cell gets weight
    exactly 1 on it (not (1 - f) + f), so the rows (columns) inside a cell are equal and
    a caller can compute each distinct row once. None when off the canvas.
    """
    fp = _footprint(family, H_px_tag, shape)
    if fp is None:
        return None
    (x0, y0, x1, y1), k, M = fp
    n = family_info(family).total_width
    Wx = _axis_weights(M[0, 0], M[0, 2] + x0, x0, x1, shape[1], n, k)
    Wy = _axis_weights(M[1, 1], M[1, 2] + y0, y0, y1, shape[0], n, k)
    return Wy, Wx


def _axis_weights(
    scale: float, shift: float, lo: int, hi: int, size: int, n: int, k: int
) -> NDArray[np.float64]:
    """(size, n) cell weights of output pixels lo..hi-1 (others 0) for pixel = scale·texel + shift."""
    p = np.arange(lo, hi)
    u = (p - shift) / scale  # texel coordinate, OpenCV centres
    i0 = np.floor(u).astype(np.intp)
    f = u - i0
    W = np.zeros((size, n))
    for idx, wt in ((i0, 1.0 - f), (i0 + 1, f)):
        ok = (idx >= 0) & (idx < n * k)
        np.add.at(W, (p[ok], idx[ok] // k), wt[ok])
    one = (i0 >= 0) & (i0 + 1 < n * k) & (i0 // k == (i0 + 1) // k)
    W[p[one], i0[one] // k] = 1.0
    return W
