"""Synthetic views of tags with known poses, for the detector's tests and benchmark.

Each tag is drawn by :func:`tagvio.raster.draw_tag` through the homography
``H = K [r1 r2 t] diag(s, s, 1)`` of its pose T_CA (tag plane in units of the tag size s,
x right, y down), so the truth is exact up to the rasteriser's anti-aliasing. A lens is
simulated by resampling an ideal pinhole image through the camera's distortion
(:func:`distort`): pixel (u, v) of the distorted image shows the ideal image at
``camera.undistort_pixels((u, v))``, the very function the detector inverts.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.geometry import invert
from tagvio.raster import draw_tag
from tagvio.tagmap import TagMap


@dataclass(frozen=True)
class PlacedTag:
    """A tag to draw: family, id, size (m, black border edge) and pose T_CA (4x4)."""

    family: str
    id: int
    size: float
    T_CA: NDArray[np.float64]


def homography(K: NDArray[np.float64], T_CA: NDArray[np.float64], size: float) -> NDArray[np.float64]:
    """Tag plane (units of the tag size) -> pixels: K [r1 r2 t] diag(s, s, 1)."""
    return K @ np.column_stack([T_CA[:3, 0] * size, T_CA[:3, 1] * size, T_CA[:3, 3]])


def render(
    K: NDArray[np.float64],
    width: int,
    height: int,
    tags: Iterable[PlacedTag],
    *,
    background: float = 0.75,
    noise_sigma: float = 0.0,
    seed: int = 0,
) -> NDArray[np.uint8]:
    """A pinhole (undistorted) uint8 view of the tags on a uniform background."""
    canvas = np.full((height, width), background, dtype=np.float32)
    for t in tags:
        if t.T_CA[2, 3] <= 0.0:
            continue
        draw_tag(canvas, t.family, t.id, homography(K, t.T_CA, t.size))
    img = canvas * 255.0
    if noise_sigma > 0.0:
        img += np.random.default_rng(seed).normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def distort(ideal: NDArray[np.uint8], camera: CameraModel) -> NDArray[np.uint8]:
    """Resample a pinhole image (same K) into what the lens of ``camera`` would record."""
    h, w = ideal.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    src = camera.undistort_pixels(np.stack([u.ravel(), v.ravel()], axis=1)).astype(np.float32)
    mx = src[:, 0].reshape(h, w)
    my = src[:, 1].reshape(h, w)
    return cv2.remap(ideal, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def map_view(
    tag_map: TagMap,
    K: NDArray[np.float64],
    width: int,
    height: int,
    T_WC: NDArray[np.float64],
    *,
    margin_px: float = 0.0,
) -> list[PlacedTag]:
    """The map's tags whose four corners project inside the image (shrunk by ``margin_px``)."""
    T_CW = invert(T_WC)
    out = []
    for t in tag_map:
        T_CA = T_CW @ t.T_WA
        c = t.corners_world() @ T_CW[:3, :3].T + T_CW[:3, 3]
        if np.any(c[:, 2] <= 0.05):
            continue
        px = c @ K.T
        px = px[:, :2] / px[:, 2:]
        if (
            px[:, 0].min() < margin_px
            or px[:, 1].min() < margin_px
            or px[:, 0].max() > width - 1 - margin_px
            or px[:, 1].max() > height - 1 - margin_px
        ):
            continue
        out.append(PlacedTag(tag_map.family, t.id, t.size, T_CA))
    return out
