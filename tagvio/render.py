"""The synthetic camera: what a calibrated camera at a pose sees of a tag map.

Pure (numpy + OpenCV, no I/O, no clock): the camera service, ``tagvio render`` and the
lockstep experiment all call :class:`Renderer`, which is the stable API::

    r = Renderer(tag_map, camera, Effects(noise_sigma=2.0), seed=1)
    img = r.render(T_WC)                         # uint8, camera.height x camera.width
    img = r.render(T_WC, v_W=v, w_C=w)           # with motion blur / rolling shutter

``T_WC`` is the camera pose in the map frame (4x4; camera frame = OpenCV optical: x right,
y down, z forward); ``v_W`` the camera's linear velocity in the map frame (m/s) and
``w_C`` its angular velocity in the camera frame (rad/s), constant over one frame. The
pose is the one at mid-exposure of the middle image row, the instant a Frame is stamped.

How a frame is made (each output pixel is traced, distortion is exact):

1. Tags are grouped by plane (same normal and offset: all the floor tags of a seed map
   are one plane). Each plane gets a texture once, at construction: the tags drawn by
   :func:`tagvio.raster.draw_tag` through their own homography onto white paper at
   ``texel_m`` per texel (1 mm), plus box-filtered mip levels (2, 4, 8, ... mm). Tags
   axis-aligned in their plane (every tag of a seed map) skip the warp: the same texels
   from :func:`tagvio.raster.separable_weights`, computed once per size and phase. A
   turned tag (a misprinted map's) is drawn 4 x 4 times finer and averaged per texel
   (``_draw_supersampled`` says why).
2. Once per camera, every output pixel centre (OpenCV convention: pixel (row i, column
   j) is at (j, i)) is turned into its ideal ray by :func:`pixel_rays`: the rays of
   ``CameraModel.normalize``, the function the detector uses to undo distortion
   (plumb_bob or equidistant), by a faster solve for radial lenses.
3. Per frame and plane, the ray -> plane intersection is a homography of the normalized
   coordinates, so the texture coordinates of all pixels are one ``cv2.perspectiveTransform``
   and the image one ``cv2.remap`` (bilinear) from the mip level whose texel is closest
   below the pixel footprint: a far tag blurs to grey, it never aliases into another code.
   One level serves the whole frame unless the footprints span more than 1.5 levels (an
   oblique or wide-angle view): then each pixel takes its own level (one remap per level).
   The floor plane (the one with the most tags) is opaque and continues as a grey floor
   beyond the paper; other planes are composited over it, far to near, with coverage.
4. Effects (:class:`Effects`, all off by default), in the order a sensor applies them:
   motion blur (the mean of sub-frames spread over ``exposure_s``, as many as the image
   motion needs), rolling shutter (row r is exposed ``(r - (H-1)/2)/(H-1) *
   rolling_shutter_s`` after the middle row: one pose per row), vignetting (gain
   ``1 - vignetting * (r / r_corner)^2``), per-frame gain jitter, shot noise (variance
   ``shot_noise * DN``) and Gaussian read noise (``noise_sigma`` DN), then rounding to uint8.

Determinism: the noise and gain of frame ``index`` come from a generator seeded with
``(seed, index)``; ``index`` counts ``render`` calls unless given. Gaussian fields are
cut at random offsets from a bank drawn once per renderer (cheap, and deterministic).

Speed (``make bench``, bench/bench_render.py): a clean 720x480 frame costs a few ms here;
building a renderer for the seed map (textures and ray table) some 50-100 ms, which a
restarted camera service pays before its first frame.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.geometry import exp_so3_batch, invert
from tagvio.raster import draw_tag, is_axis_aligned, separable_weights
from tagvio.tagfamily import family_info, tag_bitmap
from tagvio.tagmap import Tag, TagMap

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

__all__ = ["Effects", "Photometry", "Renderer", "noise_bank", "pixel_rays", "pose_at"]

log = logging.getLogger("tagvio.render")

_MAX_LEVELS = 7
_EPS_W = 1e-9
_MAX_TEXELS = 1 << 26
"""Largest finest-level texture of one plane (64 MB); a larger map gets coarser texels."""
_SUPERSAMPLE = 4
"""Sub-texels per texel side when a rotated tag is drawn into a plane texture (_draw_supersampled)."""
_BLUR_STEP_PX = 1.0
_NEWTON_ITERATIONS = 12
"""Enough for the ray table of any lens within its monotonic range (quadratic convergence
from the undistorted ray; 4-5 steps for the shipped calibrations)."""
_PER_PIXEL_SPREAD = 1.5
"""Footprint spread (in mip levels, log2) over a view above which each pixel picks its own
level; below it one level per frame (no seams, no flicker at a level boundary)."""


@dataclass(frozen=True)
class Effects:
    """Image effects of the synthetic camera; every default is 'off' (a clean frame).

    Attributes:
        noise_sigma: Gaussian read noise, standard deviation in DN (0..255 scale).
        shot_noise: photon noise: variance in DN^2 per DN of signal (0.1 -> a 200 DN
            pixel has sigma 4.5 DN).
        exposure_s: exposure time; with a velocity given and ``motion_blur`` on, the
            frame is the mean over this interval (centred on the stamp).
        motion_blur: turn the exposure-time blur on or off.
        max_blur_samples: most sub-frames averaged for motion blur (cost grows linearly).
        vignetting: relative darkening at the image corners (0.2 = corners at 80 %).
        gain_jitter: standard deviation of a per-frame global gain around 1.
        rolling_shutter_s: readout time from the first to the last row (0 = global shutter).
    """

    noise_sigma: float = 0.0
    shot_noise: float = 0.0
    exposure_s: float = 0.0
    motion_blur: bool = True
    max_blur_samples: int = 16
    vignetting: float = 0.0
    gain_jitter: float = 0.0
    rolling_shutter_s: float = 0.0

    @classmethod
    def from_settings(cls, settings: object) -> Effects:
        """The effects an object names by field (a camera Config, ``tagvio render``'s arguments).

        One mapping from settings to effects for every caller; a field the object lacks stays off.
        """
        return cls(**{f.name: getattr(settings, f.name) for f in fields(cls) if hasattr(settings, f.name)})

    def __post_init__(self) -> None:
        for name in ("noise_sigma", "shot_noise", "exposure_s", "vignetting", "gain_jitter"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"Effects.{name} must be a finite number >= 0, got {v!r}")
        if not math.isfinite(self.rolling_shutter_s) or self.rolling_shutter_s < 0:
            raise ValueError(f"Effects.rolling_shutter_s must be >= 0, got {self.rolling_shutter_s!r}")
        if self.vignetting >= 1.0:
            raise ValueError("Effects.vignetting must be < 1 (1 = black corners)")
        if self.max_blur_samples < 1:
            raise ValueError("Effects.max_blur_samples must be >= 1")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> Effects:
        """Effects from the keys of a mapping that name its fields (others, e.g. fx, are ignored).

        A scenario's ``camera:`` section (DESIGN.md section 5) can be passed as it is.
        """
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})

    @property
    def photometric(self) -> bool:
        """True when any per-pixel intensity effect is on (noise, gain, vignetting)."""
        return bool(self.noise_sigma or self.shot_noise or self.vignetting or self.gain_jitter)


@dataclass(frozen=True)
class Photometry:
    """Scene brightness in DN at the nominal exposure: paper, ink and the bare floor."""

    paper_dn: float = 215.0
    ink_dn: float = 22.0
    floor_dn: float = 95.0
    paper_margin_m: float = 0.03
    """White paper kept around the outermost tags of a plane."""


def pose_at(T_WC: F64, t_s: float | F64, v_W: F64 | None, w_C: F64 | None) -> F64:
    """Camera pose(s) ``t_s`` seconds after ``T_WC`` at constant velocity.

    Rotation R_WC(t) = R_WC · exp([w_C]x t) (w_C in the camera frame), position
    p(t) = p + v_W t. ``t_s`` scalar -> (4, 4); array of n times -> (n, 4, 4).
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    out = np.repeat(np.asarray(T_WC, dtype=np.float64)[None], len(t), axis=0)
    if w_C is not None and np.any(w_C):
        out[:, :3, :3] = out[:, :3, :3] @ exp_so3_batch(t[:, None] * np.asarray(w_C, dtype=np.float64))
    if v_W is not None and np.any(v_W):
        out[:, :3, 3] += t[:, None] * np.asarray(v_W, dtype=np.float64)[None]
    return out[0] if np.ndim(t_s) == 0 else out


@dataclass
class _Plane:
    """A textured plane: P frame (x, y in the plane, z its normal = the tags' z)."""

    T_WP: F64
    a0: float
    b0: float
    texel_m: float
    levels: list[U8]
    opaque: bool
    extent_P: F64  # (4, 2) paper corners in plane coordinates, m
    tag_ids: tuple[int, ...]
    alpha: list[U8] = field(default_factory=list)

    def texel_from_plane(self, level: int) -> F64:
        """3x3 from plane metric (a, b, 1) to texel coordinates (OpenCV centres) at a level."""
        tau = self.texel_m * (1 << level)
        return np.array(
            [[1.0 / tau, 0.0, -self.a0 / tau - 0.5], [0.0, 1.0 / tau, -self.b0 / tau - 0.5], [0.0, 0.0, 1.0]]
        )


def _group_planes(tags: Iterable[Tag]) -> list[list[Tag]]:
    """Coplanar tags together (same normal and offset to 1e-6), the largest group first."""
    tags = list(tags)
    if not tags:
        return []
    T = np.stack([t.T_WA for t in tags])
    n = np.round(T[:, :3, 2], 6) + 0.0
    d = np.round(np.einsum("ij,ij->i", T[:, :3, 2], T[:, :3, 3]), 6) + 0.0
    groups: dict[tuple[float, ...], list[Tag]] = {}
    for t, key in zip(tags, np.c_[n, d].tolist(), strict=True):
        groups.setdefault(tuple(key), []).append(t)
    return sorted(groups.values(), key=len, reverse=True)


def _tag_affines(tags: list[Tag], T_PW: F64, family: str) -> tuple[F64, F64]:
    """(A, corners): per tag the map tag plane -> plane P, and its printed outline in P.

    A (n, 3, 3) maps tag-plane coordinates in units of the tag size to P metres; corners
    (n, 4, 2), m, are the four corners of the tag's full printed width.
    """
    info = family_info(family)
    half = info.total_width / (2.0 * info.width_at_border)  # printed half-width in tag sizes
    outline = np.array([[-half, -half, 1.0], [half, -half, 1.0], [half, half, 1.0], [-half, half, 1.0]])
    T_PA = T_PW @ np.stack([t.T_WA for t in tags])
    size = np.array([t.size for t in tags])[:, None]
    A = np.zeros((len(tags), 3, 3))
    A[:, :2, 0] = size * T_PA[:, :2, 0]
    A[:, :2, 1] = size * T_PA[:, :2, 1]
    A[:, :2, 2] = T_PA[:, :2, 3]
    A[:, 2, 2] = 1.0
    pts = (outline @ A.transpose(0, 2, 1))[:, :, :2]
    return A, pts


def _paper_extent(pts: F64, texel_m: float, margin_m: float) -> tuple[F64, NDArray[np.int_], float]:
    """(lower corner (2,) m, size in texels (2,), texel m) of the paper around the printed tags.

    The size is a multiple of the coarsest pyramid level; a paper beyond _MAX_TEXELS gets
    coarser texels (doubled until it fits, logged).
    """
    allp = pts.reshape(-1, 2)
    step = 1 << (_MAX_LEVELS - 1)
    while True:
        lo = np.floor((allp.min(axis=0) - margin_m) / texel_m) * texel_m
        hi = allp.max(axis=0) + margin_m
        n = np.ceil((hi - lo) / texel_m / step).astype(int) * step
        if int(n[0]) * int(n[1]) <= _MAX_TEXELS:
            return lo, n, texel_m
        texel_m *= 2.0
        log.warning(
            "plane of %d tags larger than %d texels: texel raised to %.1f mm",
            len(pts),
            _MAX_TEXELS,
            texel_m * 1e3,
        )


def _draw_tags(canvas: U8, tags: list[Tag], family: str, H: F64, px: F64, look: Photometry) -> None:
    """Draw each tag through its homography H (tag plane -> texel) into ``canvas``, in place.

    ``px`` (n, 4, 2): the printed corners in texels. Axis-aligned tags of one size and
    sub-texel phase share their weights (their patches differ in position only) and are
    drawn together; the others one patch each.
    """
    h, w = canvas.shape
    box = np.concatenate([np.floor(px.min(axis=1)) - 2, np.ceil(px.max(axis=1)) + 3], axis=1).astype(int)
    box = np.clip(box, 0, [w, h, w, h])  # (n, 4) patch x0, y0, x1, y1 around each tag
    boxes: list[list[int]] = box.tolist()
    aligned = is_axis_aligned(H)
    # the sharing key is rounded far below any visible offset (1e-9 texel)
    local = np.round(np.c_[H[:, 0, 0], H[:, 1, 1], H[:, 0, 2] - box[:, 0], H[:, 1, 2] - box[:, 1]], 9)
    keys: list[list[float]] = np.asarray(local).tolist()
    groups: dict[tuple[float, ...], list[int]] = {}
    for i, (x0, y0, x1, y1), key in zip(range(len(tags)), boxes, keys, strict=True):
        if aligned[i]:
            groups.setdefault((y1 - y0, x1 - x0, *key), []).append(i)
            continue
        patch = _draw_supersampled(family, tags[i].id, H[i], (x0, y0, x1, y1))
        region = canvas[y0:y1, x0:x1]
        # tags never overlap in a valid map; min() keeps the darker ink if they touch
        np.minimum(region, _ink(patch, look), out=region)
    for members in groups.values():
        _draw_aligned(canvas, [tags[i].id for i in members], family, H[members], box[members], look)


def _draw_supersampled(family: str, tag_id: int, H: F64, box: tuple[int, int, int, int]) -> F32:
    """One rotated tag's patch of texels (box x0, y0, x1, y1), each the mean over its area.

    Why: draw_tag samples its bitmap at texel centres (bilinear), so an edge that crosses a
    texel at a slant lands up to ~0.25 texel off, fixed in the texture (the same error in
    every frame, which a map refinement then takes for the map). Drawing _SUPERSAMPLE times
    finer and averaging each block gives each texel its area coverage. Measured on a
    misprinted seed map (tags turned up to 0.5 deg), detector corners against the projection
    of the same tags, RMS: 0.171 -> 0.148 px at 0.8 m, 0.215 -> 0.138 px at 0.45 m (0.25 mm
    texels: 0.141 / 0.135), 0.68 -> 0.53 px at 0.2 m, where what is left is the 1 mm texel
    magnified (0.13 px with 0.25 mm texels, which the seed map's 64 MB cap does not allow).
    Axis-aligned tags keep the faster separable path (draw_tag's sampling): on the half-mm
    grid where mapgen puts them their corners come back as from this one (seed map, 0.45 /
    0.8 m: 0.081 / 0.151 px either way); an aligned tag off that grid (+0.25 mm) does not
    (0.233 against 0.142 px at 0.45 m). Area weights there would change every nominal
    render (up to 34 DN on edge texels), so they are left for a change of their own.
    """
    x0, y0, x1, y1 = box
    f = _SUPERSAMPLE
    # fine texel (OpenCV centres) u_f = f (u - x0 + 0.5) - 0.5: a coarse texel is f x f fine ones
    fine = np.array([[f, 0.0, f * (0.5 - x0) - 0.5], [0.0, f, f * (0.5 - y0) - 0.5], [0.0, 0.0, 1.0]])
    patch = np.ones(((y1 - y0) * f, (x1 - x0) * f), dtype=np.float32)
    draw_tag(patch, family, tag_id, fine @ H)
    return np.asarray(cv2.resize(patch, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA), dtype=np.float32)


def _pyramid(canvas: U8) -> list[U8]:
    """``canvas`` and its _MAX_LEVELS - 1 halvings (area averaging)."""
    levels = [canvas]
    for _ in range(_MAX_LEVELS - 1):
        prev = levels[-1]
        half_size = (prev.shape[1] // 2, prev.shape[0] // 2)
        levels.append(np.asarray(cv2.resize(prev, half_size, interpolation=cv2.INTER_AREA), dtype=np.uint8))
    return levels


def _build_plane(tags: list[Tag], family: str, texel_m: float, look: Photometry, opaque: bool) -> _Plane:
    """Draw a group of coplanar tags on paper; P = the floor frame W if the tags lie on z = 0."""
    first = tags[0].T_WA
    floorlike = np.allclose(first[:3, 2], [0, 0, 1], atol=1e-6) and abs(first[2, 3]) < 1e-6
    T_WP = np.eye(4) if floorlike else first.copy()
    A, pts = _tag_affines(tags, invert(T_WP), family)
    lo, n, texel_m = _paper_extent(pts, texel_m, look.paper_margin_m)
    w, h = int(n[0]), int(n[1])
    a0, b0 = float(lo[0]), float(lo[1])
    canvas = np.full((h, w), look.paper_dn, dtype=np.uint8)
    S = np.array(
        [
            [1.0 / texel_m, 0.0, -a0 / texel_m - 0.5],
            [0.0, 1.0 / texel_m, -b0 / texel_m - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    H = S @ A  # (n, 3, 3) tag plane -> texel (OpenCV centres)
    _draw_tags(canvas, tags, family, H, pts @ S[:2, :2].T + S[:2, 2], look)
    levels = _pyramid(canvas)
    alpha = [] if opaque else [np.full(lv.shape, 255, dtype=np.uint8) for lv in levels]
    extent = np.array(
        [[a0, b0], [a0 + w * texel_m, b0], [a0 + w * texel_m, b0 + h * texel_m], [a0, b0 + h * texel_m]]
    )
    return _Plane(
        T_WP=T_WP,
        a0=a0,
        b0=b0,
        texel_m=texel_m,
        levels=levels,
        opaque=opaque,
        extent_P=extent,
        tag_ids=tuple(t.id for t in tags),
        alpha=alpha,
    )


def _ink(patch: F32, look: Photometry) -> U8:
    """Paper and ink DN of a drawn patch (float32 reflectance 0..1, 1 = paper)."""
    contrast = look.paper_dn - look.ink_dn
    return np.asarray(np.rint(look.ink_dn + contrast * np.clip(patch, 0.0, 1.0)), dtype=np.uint8)


def _draw_aligned(
    canvas: U8, tag_ids: list[int], family: str, H: F64, box: NDArray[np.int_], look: Photometry
) -> None:
    """Tags of one size and sub-texel phase, axis-aligned on the plane, drawn without a warp.

    Why: this is most of a seed map, and one warpPerspective pair per tag dominated the
    renderer's start-up. raster.separable_weights gives draw_tag's result as
    ``(1 - C) + Wy B Wx^T``; the distinct rows of Wy (and of Wx) are few (one per cell
    plus the pixels on cell edges), so every tag's patch is computed at that small size,
    turned into DN exactly as the warped patch would be, and then expanded by index.
    ``H`` (m, 3, 3) and ``box`` (m, 4) are the tags' homographies and patch boxes; all
    patches have the same shape and the same weights (those of the first tag).
    """
    x0, y0, x1, y1 = box[0]
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    weights = separable_weights(family, shift @ H[0], (int(y1 - y0), int(x1 - x0)))
    if weights is None:
        return
    Wy, Wx = weights
    Wy_u, iy = _runs(Wy)
    Wx_u, ix = _runs(Wx)
    bitmaps = np.stack([tag_bitmap(family, i) for i in tag_ids]) / 255.0
    value = (Wy_u @ bitmaps @ Wx_u.T).astype(np.float32)
    cover = np.outer(Wy_u.sum(axis=1), Wx_u.sum(axis=1)).astype(np.float32)
    # the float32 steps of draw_tag on a patch of ones: (1 * (1 - cover)) + value
    drawn = _ink((np.float32(1.0) - cover) + value, look)
    patches = drawn.take(ix.ravel(), axis=2).take(
        iy.ravel(), axis=1
    )  # C order: one tag's patch is contiguous
    for (x0, y0, x1, y1), patch in zip(box.tolist(), patches, strict=True):
        region = canvas[y0:y1, x0:x1]
        np.minimum(region, patch, out=region)


def _runs(W: F64) -> tuple[F64, NDArray[np.intp]]:
    """The rows of ``W`` with each run of equal consecutive rows once, and every row's run."""
    new = np.r_[True, np.any(W[1:] != W[:-1], axis=1)]
    return W[new], np.cumsum(new) - 1


def pixel_rays(camera: CameraModel) -> tuple[F64, F64]:
    """Ideal normalized coordinates (x, y), each (height, width), of every pixel centre.

    The same rays as ``camera.normalize`` of all pixels (to ~1e-12), faster: undistorting
    the 345,600 pixels of a 720x480 camera with OpenCV took ~0.1 s of every renderer start.
    A radial model (plumb_bob without tangential terms, equidistant) is inverted by Newton
    on the distorted radius, in which the ray is a scale of the distorted point; pixels
    mirrored about the principal point share one solve. Other models, and pixels outside
    the model's monotonic range (beyond its fold, where the inverse is not unique), take
    ``camera.normalize`` itself.
    """
    h, w = camera.height, camera.width
    xd = (np.arange(w, dtype=np.float64) - camera.cx) / camera.fx
    yd = (np.arange(h, dtype=np.float64) - camera.cy) / camera.fy
    D = camera.D
    fisheye = camera.model == "equidistant"
    if fisheye:
        coeffs = D[:4]
    elif camera.has_distortion and not np.any(D[2:4]):
        coeffs = D[[0, 1, 4]]
    else:
        norm = camera.normalize(np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=2).reshape(-1, 2))
        return norm[:, 0].reshape(h, w), norm[:, 1].reshape(h, w)
    xu, ix = np.unique(xd * xd, return_inverse=True)
    yu, iy = np.unique(yd * yd, return_inverse=True)
    q = yu[:, None] + xu[None, :]  # squared distorted radius
    s, ok = _solve_radial(coeffs, q, limit=(math.pi / 2) ** 2 if fisheye else math.inf)
    if fisheye:  # s scales the distorted radius to the angle theta; the ray is tan(theta)
        rd = np.sqrt(q)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(rd > 0, np.tan(s * rd) / rd, s)
    s = s.take(iy.ravel(), axis=0).take(ix.ravel(), axis=1)
    nx = xd[None, :] * s
    ny = yd[:, None] * s
    bad = ~ok.take(iy.ravel(), axis=0).take(ix.ravel(), axis=1)
    if np.any(bad):
        rows, cols = np.nonzero(bad)
        norm = camera.normalize(np.stack([cols, rows], axis=1).astype(np.float64))
        nx[rows, cols], ny[rows, cols] = norm[:, 0], norm[:, 1]
    return nx, ny


def _solve_radial(coeffs: F64, q: F64, limit: float) -> tuple[F64, NDArray[np.bool_]]:
    """Scale s solving t (1 + k1 t^2 + k2 t^4 + ...) = rd for t = s rd (rd^2 = q), and its validity.

    ``coeffs`` = (k1, k2, ...). Newton from s = 1 (no distortion). A solution counts
    (``ok``) where Newton converged and t^2 is below the first fold of the model (where
    d rd / dt = 0) and below ``limit``: there rd(t) is increasing from 0, so the root is
    the one OpenCV's iteration finds.
    """
    powers = np.arange(1, len(coeffs) + 1)
    roots = np.roots(np.r_[1.0, (2 * powers + 1) * coeffs][::-1])  # of d rd / dt, in t^2
    folds = roots.real[(np.abs(roots.imag) < 1e-12) & (roots.real > 0)]
    t2_max = min(limit, float(folds.min())) if folds.size else limit
    s = np.ones_like(q)
    step = np.zeros_like(q)
    with np.errstate(all="ignore"):
        for _ in range(_NEWTON_ITERATIONS):
            t2 = s * s * q
            g = np.zeros_like(q)
            dg = np.zeros_like(q)
            for p, c in zip(powers[::-1], coeffs[::-1], strict=True):  # Horner in t^2
                g = t2 * (g + c)
                dg = t2 * (dg + (2 * p + 1) * c)
            step = (s * (1.0 + g) - 1.0) / (1.0 + dg)
            s -= step
            if np.max(np.abs(step)) < 1e-15:
                break
        ok = (np.abs(step) < 1e-12) & (s * s * q < t2_max) & (s > 0)
    return s, ok


def _median(x: F64) -> float:
    """np.median of a 1-D array, without the numpy.ma import np.median costs on first use."""
    v = np.sort(x)
    n = len(v)
    return float((v[(n - 1) // 2] + v[n // 2]) / 2.0)


@lru_cache(maxsize=8)
def noise_bank(seed: int, height: int, width: int) -> F32:
    """The standard-normal field that a renderer's noise frames are cut from (read-only).

    One per seed and image size, shared by every renderer of that seed (``with_effects``
    copies included). Module-level so that a caller can draw it ahead, on another thread
    while the textures are built: numpy draws it without holding the GIL.
    """
    bank = np.random.default_rng([seed, 0x5EED]).standard_normal(
        (2 * height + 61, 2 * width + 67), dtype=np.float32
    )
    bank.setflags(write=False)
    return bank


def _interp_weights(nodes: NDArray[np.int_], size: int) -> F64:
    """(size, len(nodes)) linear-interpolation weights from samples at ``nodes`` to 0..size-1."""
    x = np.arange(size, dtype=np.float64)
    idx = np.clip(np.searchsorted(nodes, x, side="right") - 1, 0, len(nodes) - 2)
    x0, x1 = nodes[idx], nodes[idx + 1]
    t = np.clip((x - x0) / np.maximum(x1 - x0, 1), 0.0, 1.0)
    W = np.zeros((size, len(nodes)))
    W[np.arange(size), idx] = 1.0 - t
    W[np.arange(size), idx + 1] += t
    return W


class Renderer:
    """Renders uint8 mono frames of ``tag_map`` as seen by ``camera`` (see the module doc).

    Args:
        tag_map: the tags to draw (any poses; coplanar tags share one texture).
        camera: intrinsics, distortion and image size of the output frames.
        effects: image effects (default: none).
        seed: seed of the per-frame noise and gain (frame ``index`` -> ``(seed, index)``).
        texel_m: texel of the finest texture level, m (1 mm; memory ~ area / texel^2 bytes).
        look: scene brightness.
        extra: tags drawn beside the map's, ids may repeat (the world is not always the map:
            a second print of an id, an unmapped tag); a print 1 mm above the floor lies on
            it, covering what is under its paper. Not in :meth:`visible_corners` (the map's).
    """

    def __init__(
        self,
        tag_map: TagMap,
        camera: CameraModel,
        effects: Effects | None = None,
        seed: int = 0,
        *,
        texel_m: float = 0.001,
        look: Photometry | None = None,
        extra: Sequence[Tag] = (),
    ) -> None:
        if texel_m <= 0:
            raise ValueError("texel_m must be positive")
        self.tag_map = tag_map
        self.camera = camera
        self.effects = effects or Effects()
        self.seed = int(seed)
        self.look = look or Photometry()
        self.index = 0
        groups = _group_planes([*tag_map, *extra])
        self._planes = [
            _build_plane(g, tag_map.family, texel_m, self.look, opaque=(i == 0)) for i, g in enumerate(groups)
        ]
        self._texel_m = texel_m
        h, w = camera.height, camera.width
        nx, ny = pixel_rays(camera)
        self._nx = nx.astype(np.float32)
        self._ny = ny.astype(np.float32)
        self._norm = np.stack([self._nx, self._ny], axis=2).reshape(h * w, 1, 2)
        self._nbox = np.array([[nx.min(), ny.min()], [nx.max(), ny.max()]], dtype=np.float64)
        self._row_t = (
            (np.arange(h) - (h - 1) / 2.0) / max(h - 1, 1) if h > 1 else np.zeros(1)
        )  # rolling-shutter row offsets in units of the readout time
        self._vignette: F32 | None = None

    # -- public ---------------------------------------------------------------------------

    def with_effects(self, effects: Effects, seed: int | None = None) -> Renderer:
        """A renderer of the same map and camera with other effects (textures shared, no rebuild)."""
        r = copy.copy(self)
        r.effects = effects
        r.seed = self.seed if seed is None else int(seed)
        r.index = 0
        r._vignette = None
        return r

    def warm_up(self) -> None:
        """Do now the one-off work the first frame would do: it then costs what any frame does.

        A restarted camera service calls this before its first Truth arrives: the noise
        bank and vignette map are made, and one frame is traced from 1 m above the middle
        of the map (first use of the remap path), without counting as a frame.
        """
        fx = self.effects
        if fx.vignetting:
            self._vignette_map()
        if fx.noise_sigma or fx.shot_noise:
            noise_bank(self.seed, self.camera.height, self.camera.width)
        T = np.eye(4)
        if self._planes:
            floor = self._planes[0]
            T[:3, 3] = (
                floor.T_WP[:3, :2] @ floor.extent_P.mean(axis=0) + floor.T_WP[:3, 3] - floor.T_WP[:3, 2]
            )
        self._geometry(T, 0.0, 0.0, None, None)

    @property
    def planes(self) -> int:
        """Number of textured planes (1 for a seed floor map)."""
        return len(self._planes)

    def render(
        self,
        T_WC: F64,
        *,
        v_W: F64 | None = None,
        w_C: F64 | None = None,
        index: int | None = None,
    ) -> U8:
        """The frame seen from ``T_WC`` (mid-exposure of the middle row), uint8 H x W.

        Args:
            T_WC: camera pose in the map frame, 4x4.
            v_W: camera linear velocity in the map frame, m/s (motion blur, rolling shutter).
            w_C: camera angular velocity in the camera frame, rad/s.
            index: frame number seeding noise and gain; default: the count of render calls.
        """
        T_WC = np.asarray(T_WC, dtype=np.float64)
        if index is None:
            index = self.index
        self.index = index + 1
        fx = self.effects
        moving = (v_W is not None and np.any(v_W)) or (w_C is not None and np.any(w_C))
        rs = fx.rolling_shutter_s if moving else 0.0
        offsets = [0.0]
        if moving and fx.motion_blur and fx.exposure_s > 0:
            n = self._blur_samples(T_WC, v_W, w_C)
            offsets = [((k + 0.5) / n - 0.5) * fx.exposure_s for k in range(n)]
        if len(offsets) == 1 and not fx.photometric:
            img = self._geometry(T_WC, offsets[0], rs, v_W, w_C)
            if img.dtype == np.uint8:
                return np.asarray(img, dtype=np.uint8)
            return np.clip(img + 0.5, 0, 255).astype(np.uint8)
        acc = np.zeros((self.camera.height, self.camera.width), dtype=np.float32)
        if len(offsets) > 2 and len(self._planes) == 1:
            self._blur_floor(acc, T_WC, offsets, rs, v_W, w_C)
        else:
            for dt in offsets:
                acc += self._geometry(T_WC, dt, rs, v_W, w_C)
        if len(offsets) > 1:
            acc *= np.float32(1.0 / len(offsets))
        return self._photometric(acc, index)

    def _rows(self, T_WC: F64, dt: float, rs: float, v_W: F64 | None, w_C: F64 | None) -> F64:
        """Poses (n, 4, 4) at offset ``dt``: one per row with a rolling shutter, else one."""
        if rs > 0:
            return np.asarray(pose_at(T_WC, dt + rs * self._row_t, v_W, w_C))
        return np.asarray(pose_at(T_WC, dt, v_W, w_C))[None]

    def _blur_floor(
        self, acc: F32, T_WC: F64, offsets: list[float], rs: float, v_W: F64 | None, w_C: F64 | None
    ) -> None:
        """Motion blur of a single-plane map, one remap per sub-frame.

        Texture coordinates are exact at the first and last sub-frame and linear in
        between; the neglected term is second order in the motion during one exposure
        (tests/core/test_render.py measures it against exact sub-frames).
        """
        plane = self._planes[0]
        full = slice(None)
        mid = self._homographies(plane, self._rows(T_WC, 0.0, rs, v_W, w_C))
        level = self._level(plane, mid[len(mid) // 2], self._nbox)
        xy0, _ = self._maps(plane, self._rows(T_WC, offsets[0], rs, v_W, w_C), level, full, full)
        xy1, _ = self._maps(plane, self._rows(T_WC, offsets[-1], rs, v_W, w_C), level, full, full)
        per_pixel = self._pixel_levels(plane, mid[len(mid) // 2], len(plane.levels) - 1)
        n = len(offsets)
        for k in range(n):
            w = k / (n - 1)
            xy = np.asarray(cv2.addWeighted(xy0, 1.0 - w, xy1, w, 0.0), dtype=np.float32)
            cv2.accumulate(self._sample(plane, xy, level, per_pixel), acc)

    def visible_corners(self, T_WC: F64, margin_px: float = 0.0) -> dict[int, F64]:
        """Distorted pixel corners (4, 2) (C library order) of every tag wholly in view.

        Ground truth for tests and the lockstep experiment: a tag is listed when all four
        corners are in front of the camera and at least ``margin_px`` inside the image.
        """
        T_CW = invert(np.asarray(T_WC, dtype=np.float64))
        cam = self.camera
        tags = list(self.tag_map)
        if not tags:
            return {}
        corners = np.stack([t.corners_world() for t in tags])  # (n, 4, 3)
        c = corners @ T_CW[:3, :3].T + T_CW[:3, 3]
        front = np.all(c[:, :, 2] > 1e-6, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            n = c[:, :, :2] / c[:, :, 2:]
        front &= np.all(np.abs(np.nan_to_num(n, nan=99.0)) < 5.0, axis=(1, 2))
        out: dict[int, F64] = {}
        if not np.any(front):
            return out
        px = cam.project(c[front].reshape(-1, 3)).reshape(-1, 4, 2)
        lo = margin_px - 0.5
        hi = np.array([cam.width, cam.height]) - 0.5 - margin_px
        inside = np.all((px >= lo) & (px <= hi), axis=(1, 2))
        for tag, p, ok in zip((t for t, f in zip(tags, front, strict=True) if f), px, inside, strict=True):
            if ok:
                out[tag.id] = p
        return out

    # -- geometry -------------------------------------------------------------------------

    def _blur_samples(self, T_WC: F64, v_W: F64 | None, w_C: F64 | None) -> int:
        """Sub-frames needed so that consecutive ones move the image by <= 1 px (bilinear fills in)."""
        fx = self.effects
        cam = self.camera
        floor = self._planes[0] if self._planes else None
        probes = np.array([[u * cam.width, v * cam.height] for u in (0.1, 0.5, 0.9) for v in (0.1, 0.5, 0.9)])
        rays = np.c_[cam.normalize(probes), np.ones(len(probes))]
        R, p = T_WC[:3, :3], T_WC[:3, 3]
        if floor is not None:
            n_W = floor.T_WP[:3, 2]
            d = float(n_W @ floor.T_WP[:3, 3])
            dirs = rays @ R.T
            denom = dirs @ n_W
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (d - n_W @ p) / denom
            s = np.where((denom > 1e-9) & (s > 0), s, 3.0)
        else:
            s = np.full(len(rays), 3.0)
        X = p + (rays @ R.T) * s[:, None]
        ends = pose_at(T_WC, np.array([-fx.exposure_s / 2, fx.exposure_s / 2]), v_W, w_C)
        pix = []
        for T in ends:
            T_CW = invert(T)
            Xc = X @ T_CW[:3, :3].T + T_CW[:3, 3]
            Xc[:, 2] = np.maximum(Xc[:, 2], 1e-3)
            pix.append(cam.project(Xc))
        blur_px = float(np.max(np.linalg.norm(pix[1] - pix[0], axis=1)))
        return int(min(fx.max_blur_samples, max(1, math.ceil(blur_px / _BLUR_STEP_PX))))

    def _geometry(self, T_WC: F64, dt: float, rs: float, v_W: F64 | None, w_C: F64 | None) -> U8 | F32:
        """Planes traced at time offset ``dt`` (rows offset further by rolling shutter)."""
        h, w = self.camera.height, self.camera.width
        if rs > 0:
            T_rows = pose_at(T_WC, dt + rs * self._row_t, v_W, w_C)
        else:
            T_rows = pose_at(T_WC, dt, v_W, w_C)[None]
        T_mid = T_rows[len(T_rows) // 2]
        out: U8 | F32 | None = None
        order = self._planes[:1] + sorted(
            self._planes[1:], key=lambda pl: -float(np.linalg.norm(pl.T_WP[:3, 3] - T_mid[:3, 3]))
        )
        for plane in order:
            if plane.opaque:
                out = self._trace(plane, T_rows, None)
                continue
            if out is None:
                out = np.full((h, w), self.look.floor_dn, dtype=np.uint8)
            self._composite(plane, T_rows, out)
        if out is None:
            out = np.full((h, w), self.look.floor_dn, dtype=np.uint8)
        return out

    def _homographies(self, plane: _Plane, T_rows: F64) -> F64:
        """(n, 3, 3): normalized camera coordinates (x, y, 1) -> plane metric (a, b, 1)/depth."""
        T_CP = np.linalg.inv(T_rows) @ plane.T_WP
        M = np.stack([T_CP[:, :3, 0], T_CP[:, :3, 1], T_CP[:, :3, 3]], axis=2)
        return np.asarray(np.linalg.inv(M), dtype=np.float64)

    def _level(self, plane: _Plane, H: F64, box: F64) -> int:
        """Mip level: the coarsest whose texel is not larger than the median pixel footprint."""
        cam = self.camera
        (x0, y0), (x1, y1) = box
        xs = np.linspace(x0, x1, 5)
        ys = np.linspace(y0, y1, 5)
        gx, gy = np.meshgrid(xs, ys)
        g = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1)
        du = 1.0 / cam.fx
        foot = []
        for dx, dy in ((du, 0.0), (0.0, du)):
            a = g @ H.T
            b = (g + np.array([dx, dy, 0.0])) @ H.T
            ok = (a[:, 2] > _EPS_W) & (b[:, 2] > _EPS_W)
            if not np.any(ok):
                return 0
            pa = a[ok, :2] / a[ok, 2:]
            pb = b[ok, :2] / b[ok, 2:]
            foot.append(np.linalg.norm(pb - pa, axis=1))
        f = _median(np.maximum(foot[0], foot[1])) / plane.texel_m
        if not math.isfinite(f) or f < 2.0:
            return 0
        return int(min(len(plane.levels) - 1, math.floor(math.log2(f))))

    def _maps(
        self, plane: _Plane, T_rows: F64, level: int | None, rows: slice, cols: slice
    ) -> tuple[F32, int]:
        """Texture coordinates (h, w, 2) of the pixels in (rows, cols) and the level used."""
        Hs = self._homographies(plane, T_rows)
        if level is None:
            mid = Hs[len(Hs) // 2]
            level = self._level(plane, mid, self._nbox)
        G = plane.texel_from_plane(level) @ Hs
        nx = self._nx[rows, cols]
        ny = self._ny[rows, cols]
        if len(G) == 1:
            g = G[0]
            wmin = min(g[2] @ [x, y, 1.0] for x in self._nbox[:, 0] for y in self._nbox[:, 1])
            hh, ww = nx.shape
            if wmin > _EPS_W:
                if nx.shape == self._nx.shape:
                    src = self._norm
                else:
                    src = np.ascontiguousarray(np.stack([nx, ny], axis=2)).reshape(-1, 1, 2)
                xy = cv2.perspectiveTransform(src, g).reshape(hh, ww, 2)
                return xy.astype(np.float32, copy=False), level
            G = np.repeat(G, hh, axis=0)
        else:
            G = G[rows]
        c = G.astype(np.float32)[:, :, :, None]  # (h, 3, 3, 1) broadcast over columns
        wz = c[:, 2, 0] * nx + c[:, 2, 1] * ny + c[:, 2, 2]
        valid = wz > _EPS_W
        inv = np.where(valid, 1.0 / np.where(valid, wz, 1.0), np.float32(0.0)).astype(np.float32)
        u = (c[:, 0, 0] * nx + c[:, 0, 1] * ny + c[:, 0, 2]) * inv
        v = (c[:, 1, 0] * nx + c[:, 1, 1] * ny + c[:, 1, 2]) * inv
        u[~valid] = -1e6
        v[~valid] = -1e6
        return np.stack([u, v], axis=2), level

    def _trace(self, plane: _Plane, T_rows: F64, level: int | None) -> U8:
        h, w = self.camera.height, self.camera.width
        T_mid = T_rows[len(T_rows) // 2]
        if float(plane.T_WP[:3, 2] @ (T_mid[:3, 3] - plane.T_WP[:3, 3])) >= 0:
            # camera behind the floor (on the tags' +z side): it sees the floor's underside
            return np.full((h, w), self.look.floor_dn, dtype=np.uint8)
        full = slice(None)
        xy, lv = self._maps(plane, T_rows, level, full, full)
        per_pixel = None
        if level is None:
            H_mid = self._homographies(plane, T_mid[None])[0]
            per_pixel = self._pixel_levels(plane, H_mid, len(plane.levels) - 1)
        return self._sample(plane, xy, lv, per_pixel)

    def _sample(self, plane: _Plane, xy: F32, lv: int, per_pixel: NDArray[np.int8] | None) -> U8:
        """Bilinear lookup of texture coordinates ``xy`` (level ``lv``), per-pixel levels if given.

        An oblique view spans several mip levels: each pixel then takes the level of its
        own footprint (the coordinates of level l are those of lv scaled by 2^(lv - l)).
        """
        border = float(self.look.floor_dn)
        lin, const = cv2.INTER_LINEAR, cv2.BORDER_CONSTANT
        out = np.asarray(
            cv2.remap(plane.levels[lv], xy, None, lin, borderMode=const, borderValue=border), dtype=np.uint8
        )
        if per_pixel is None:
            return out
        for lvl in range(int(per_pixel.min()), int(per_pixel.max()) + 1):
            mask = per_pixel == lvl
            if lvl == lv or not np.any(mask):
                continue
            scale = 2.0 ** (lv - lvl)
            xy_l = cv2.addWeighted(xy, scale, xy, 0.0, 0.5 * scale - 0.5)  # texel centres of level lvl
            img_l = cv2.remap(plane.levels[lvl], xy_l, None, lin, borderMode=const, borderValue=border)
            np.copyto(out, np.asarray(img_l, dtype=np.uint8), where=mask)
        return out

    def _pixel_levels(self, plane: _Plane, H: F64, max_level: int) -> NDArray[np.int8] | None:
        """Per-pixel mip level (H x W) from footprints probed on a 9 x 9 pixel grid.

        None (one level for the frame) unless the footprints span _PER_PIXEL_SPREAD levels.
        """
        cam = self.camera
        n = 9
        cols = np.linspace(0, cam.width - 1, n).round().astype(int)
        rows = np.linspace(0, cam.height - 1, n).round().astype(int)
        nx = self._nx[np.ix_(rows, cols)].astype(np.float64).ravel()
        ny = self._ny[np.ix_(rows, cols)].astype(np.float64).ravel()
        g = np.stack([nx, ny, np.ones(nx.size)], axis=1)
        du = 1.0 / cam.fx
        a = g @ H.T
        foot = np.zeros(len(g))
        for d in (np.array([du, 0.0, 0.0]), np.array([0.0, du, 0.0])):
            b = (g + d) @ H.T
            ok = (a[:, 2] > _EPS_W) & (b[:, 2] > _EPS_W)
            step = np.full(len(g), np.inf)
            step[ok] = np.linalg.norm(b[ok, :2] / b[ok, 2:] - a[ok, :2] / a[ok, 2:], axis=1)
            foot = np.maximum(foot, step)
        with np.errstate(divide="ignore"):
            lam = np.log2(np.maximum(foot / plane.texel_m, 1e-9))
        lam = np.clip(np.nan_to_num(lam, posinf=max_level), 0.0, max_level).reshape(n, n)
        if lam.max() - lam.min() < _PER_PIXEL_SPREAD:
            return None
        Wy = _interp_weights(rows, cam.height)
        Wx = _interp_weights(cols, cam.width)
        field_ = Wy @ lam @ Wx.T
        return np.clip(np.floor(field_), 0, max_level).astype(np.int8)

    def _composite(self, plane: _Plane, T_rows: F64, out: U8 | F32) -> None:
        """Draw a non-floor plane over ``out`` in place, within its projected bounding box."""
        cam = self.camera
        T_mid = T_rows[len(T_rows) // 2]
        # seen from behind (camera on the +z side of the tags): paper back, not drawn
        n_W = plane.T_WP[:3, 2]
        if float(n_W @ (T_mid[:3, 3] - plane.T_WP[:3, 3])) >= 0:
            return
        e = plane.extent_P
        edge = np.concatenate([e + (np.roll(e, -1, axis=0) - e) * f for f in (0.0, 0.25, 0.5, 0.75)])
        pts_W = edge @ plane.T_WP[:3, :2].T + plane.T_WP[:3, 3]
        boxes = []
        for T in (T_rows[0], T_rows[-1]):
            T_CW = invert(T)
            Xc = pts_W @ T_CW[:3, :3].T + T_CW[:3, 3]
            if np.any(Xc[:, 2] <= 1e-6):
                boxes.append(np.array([[0.0, 0.0], [cam.width, cam.height]]))
                continue
            px = cam.project(Xc)
            boxes.append(np.array([px.min(axis=0), px.max(axis=0)]))
        b = np.array([np.min([bx[0] for bx in boxes], axis=0), np.max([bx[1] for bx in boxes], axis=0)])
        x0, y0 = np.floor(b[0]).astype(int) - 2
        x1, y1 = np.ceil(b[1]).astype(int) + 3
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
        if x1 <= x0 or y1 <= y0:
            return
        rows, cols = slice(y0, y1), slice(x0, x1)
        Hs = self._homographies(plane, T_rows[len(T_rows) // 2][None])
        box = np.array(
            [
                [self._nx[rows, cols].min(), self._ny[rows, cols].min()],
                [self._nx[rows, cols].max(), self._ny[rows, cols].max()],
            ]
        )
        level = self._level(plane, Hs[0], box)
        xy, lv = self._maps(plane, T_rows, level, rows, cols)
        lin, const = cv2.INTER_LINEAR, cv2.BORDER_CONSTANT
        col = cv2.remap(plane.levels[lv], xy, None, lin, borderMode=const, borderValue=0.0).astype(np.float32)
        a = cv2.remap(plane.alpha[lv], xy, None, lin, borderMode=const, borderValue=0.0).astype(np.float32)
        a *= np.float32(1.0 / 255.0)
        region = out[rows, cols]
        blended = region.astype(np.float32) * (1.0 - a) + col * a
        if out.dtype == np.uint8:
            region[...] = np.clip(blended + 0.5, 0, 255).astype(np.uint8)
        else:
            region[...] = blended

    # -- photometry -----------------------------------------------------------------------

    def _vignette_map(self) -> F32:
        if self._vignette is None:
            cam = self.camera
            dx2 = (np.arange(cam.width) - cam.cx) ** 2
            dy2 = (np.arange(cam.height) - cam.cy) ** 2
            r2 = dx2[None, :] + dy2[:, None]
            corners = [(0, 0), (cam.width - 1, 0), (0, cam.height - 1), (cam.width - 1, cam.height - 1)]
            r2max = max((x - cam.cx) ** 2 + (y - cam.cy) ** 2 for x, y in corners)
            self._vignette = (1.0 - self.effects.vignetting * r2 / r2max).astype(np.float32)
        return self._vignette

    def _noise(self, rng: np.random.Generator) -> F32:
        """A standard-normal field cut at a random offset from the renderer's noise bank."""
        h, w = self.camera.height, self.camera.width
        bank = noise_bank(self.seed, h, w)
        oy = int(rng.integers(0, bank.shape[0] - h))
        ox = int(rng.integers(0, bank.shape[1] - w))
        field_ = bank[oy : oy + h, ox : ox + w]
        return field_[::-1] if rng.integers(0, 2) else field_

    def _photometric(self, img: F32, index: int) -> U8:
        fx = self.effects
        rng = np.random.default_rng([self.seed, int(index)])
        out = img.astype(np.float32, copy=True) if img.dtype != np.float32 else img
        if fx.vignetting:
            out *= self._vignette_map()
        if fx.gain_jitter:
            out *= np.float32(max(0.05, 1.0 + fx.gain_jitter * rng.standard_normal()))
        if fx.shot_noise:
            sig = np.sqrt(np.maximum(out, 0.0) * np.float32(fx.shot_noise))
            out += sig * self._noise(rng)
        if fx.noise_sigma:
            out += np.float32(fx.noise_sigma) * self._noise(rng)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)
