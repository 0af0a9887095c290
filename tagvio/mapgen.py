"""``tagvio mapgen``: the seed's tag layout over any floor, as map.yaml + printable map.png/.pdf.

The seed maps are exactly periodic with a 1.46 m base tile of 96 tags (2 XL, 14 L, 32 M,
48 S; ORIGINAL-CODE.md section 3.2). A tag is kept when its whole printed square (9/5 of
the tag size for tagStandard41h12) lies on the W x H floor. Ids follow the seed: per size
class from its base (0, 100, 400, 1000), row-major (ascending y, then x); S in two blocks
like the seed's (the horizontal rows at y = 0.0735 + 0.365 k first, then the rest), which
reproduces the seed 737-tag map id for id at 4.9 x 3.45 m.

The picture is drawn from the AprilTag library's own bitmaps (tagvio.raster), at a stated
resolution in dots per metre; map pixel (u, v) is map point (u / dpm, v / dpm), the image
top-left corner being the map origin, x to the right and y down (the map frame seen from
above, z into the floor).

``--sheet A4|A3|WxH`` tiles the picture onto pages (map-pages.pdf): a grid of the pages'
printed areas (page minus ``--margin`` per side) from the map origin, row-major, each page
with crop marks at its area's corners (trim along them and butt the sheets) and a label
naming it (r<row>c<col>), its floor coordinates and its neighbours. map.yaml then records
the sheets and the tags wholly on each (``tagvio map refine`` moves a sheet's tags
together); a tag cut by a page edge is on no sheet.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.errors import TagvioError
from tagvio.geometry import transform_from_pq
from tagvio.mapsheets import Sheet, best_offset, page_size, tile
from tagvio.raster import draw_tag
from tagvio.tagfamily import DEFAULT_FAMILY, family_info
from tagvio.tagmap import SEED_CLASSES, Tag, TagMap, build_map, save_map

PERIOD_M = 1.46

_XL = [(0.256, 0.256), (0.986, 0.986)]
_L = [(x, y) for y in (0.256, 0.621, 0.986, 1.351) for x in (0.256, 0.621, 0.986, 1.351) if (x, y) not in _XL]
_M = [
    (0.6205, 0.073), (0.803, 0.073), (0.9855, 0.073), (1.168, 0.073), (1.3505, 0.073), (0.803, 0.2555),
    (1.168, 0.2555), (0.6205, 0.438), (0.803, 0.438), (0.9855, 0.438), (1.168, 0.438), (1.3505, 0.438),
    (0.073, 0.6205), (0.438, 0.6205), (0.803, 0.6205), (1.168, 0.6205), (0.073, 0.803), (0.2555, 0.803),
    (0.438, 0.803), (0.6205, 0.803), (1.3505, 0.803), (0.073, 0.9855), (0.438, 0.9855), (0.073, 1.168),
    (0.2555, 1.168), (0.438, 1.168), (0.6205, 1.168), (1.3505, 1.168), (0.073, 1.3505), (0.438, 1.3505),
    (0.803, 1.3505), (1.168, 1.3505),
]  # fmt: skip
_S = [
    (0.53, 0.0735), (0.7125, 0.0735), (0.895, 0.0735), (1.0775, 0.0735), (1.26, 0.0735), (1.4425, 0.0735),
    (0.803, 0.1645), (1.168, 0.1645), (0.803, 0.347), (1.168, 0.347), (0.53, 0.4385), (0.7125, 0.4385),
    (0.895, 0.4385), (1.0775, 0.4385), (1.26, 0.4385), (1.4425, 0.4385), (0.073, 0.5295), (0.438, 0.5295),
    (0.803, 0.5295), (1.168, 0.5295), (0.073, 0.712), (0.438, 0.712), (0.803, 0.712), (1.168, 0.712),
    (0.165, 0.8035), (0.3475, 0.8035), (0.53, 0.8035), (0.7125, 0.8035), (1.26, 0.8035), (1.4425, 0.8035),
    (0.073, 0.8945), (0.438, 0.8945), (0.073, 1.077), (0.438, 1.077), (0.165, 1.1685), (0.3475, 1.1685),
    (0.53, 1.1685), (0.7125, 1.1685), (1.26, 1.1685), (1.4425, 1.1685), (0.073, 1.2595), (0.438, 1.2595),
    (0.803, 1.2595), (1.168, 1.2595), (0.073, 1.442), (0.438, 1.442), (0.803, 1.442), (1.168, 1.442),
]  # fmt: skip
BASE_TILE: dict[str, list[tuple[float, float]]] = {"XL": _XL, "L": _L, "M": _M, "S": _S}


def _is_row_s(y: float) -> bool:
    """S tags of the seed's first id block: the horizontal rows y = 0.0735 + 0.365 k."""
    k = (y - 0.0735) / 0.365
    return abs(k - round(k)) < 1e-6


def seed_layout(width: float, height: float, family: str = DEFAULT_FAMILY) -> TagMap:
    """The seed base tile repeated over ``width`` x ``height`` metres, seed id numbering."""
    if not (math.isfinite(width) and math.isfinite(height)) or width <= 0 or height <= 0:
        raise TagvioError(f"map size must be positive, got {width} x {height} m")
    info = family_info(family)
    half_print = info.total_width / (2.0 * info.width_at_border)  # of the tag size
    tags: list[Tag] = []
    nx = math.ceil(width / PERIOD_M) + 1
    ny = math.ceil(height / PERIOD_M) + 1
    for cls, base, size in SEED_CLASSES:
        r = half_print * size
        pts = []
        for j in range(ny):
            for i in range(nx):
                for x0, y0 in BASE_TILE[cls]:
                    x, y = round(x0 + i * PERIOD_M, 6), round(y0 + j * PERIOD_M, 6)
                    if x - r >= -1e-9 and y - r >= -1e-9 and x + r <= width + 1e-9 and y + r <= height + 1e-9:
                        pts.append((x, y))
        pts.sort(key=lambda p: (p[1], p[0]))
        if cls == "S":
            pts = [p for p in pts if _is_row_s(p[1])] + [p for p in pts if not _is_row_s(p[1])]
        for k, (x, y) in enumerate(pts):
            tags.append(Tag(id=base + k, size=size, T_WA=transform_from_pq([x, y, 0.0], [1, 0, 0, 0])))
    return build_map(tags, family=family, source=f"mapgen {width} x {height} m")


def rasterize(tag_map: TagMap, width: float, height: float, dpm: float) -> NDArray[np.uint8]:
    """The printable picture of a floor map at ``dpm`` dots per metre (uint8, white paper)."""
    w_px, h_px = round(width * dpm), round(height * dpm)
    if w_px * h_px > 400_000_000:
        raise TagvioError(f"{w_px} x {h_px} px is too large; lower --dpm")
    canvas = np.ones((h_px, w_px), dtype=np.float32)
    for tag in tag_map:
        R = tag.T_WA[:3, :3]
        if not np.allclose(R, np.eye(3), atol=1e-9) or abs(tag.position[2]) > 1e-9:
            raise TagvioError(f"tag {tag.id}: only floor tags (z = 0, identity rotation) can be printed")
        x, y = tag.position[:2]
        s = tag.size * dpm
        # map point (x, y) is pixel coordinate x*dpm in the "image corner at 0" convention,
        # i.e. x*dpm - 0.5 in OpenCV's centre-at-integer convention used by draw_tag.
        H = np.array([[s, 0.0, x * dpm - 0.5], [0.0, s, y * dpm - 0.5], [0.0, 0.0, 1.0]])
        draw_tag(canvas, tag_map.family, tag.id, H)
    return np.clip(canvas * 255.0 + 0.5, 0, 255).astype(np.uint8)


def write_outputs(tag_map: TagMap, out: Path, width: float, height: float, dpm: float) -> dict[str, Any]:
    """Write map.yaml, map.png (with its physical resolution) and map.pdf into ``out``."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    save_map(tag_map, out / "map.yaml")
    img = Image.fromarray(rasterize(tag_map, width, height, dpm))
    dpi = dpm * 0.0254
    img.save(out / "map.png", dpi=(dpi, dpi))
    img.save(out / "map.pdf", resolution=dpi)
    info = {
        "tags": len(tag_map),
        "by_size": tag_map.counts_by_size(),
        "width_m": width,
        "height_m": height,
        "dots_per_metre": dpm,
        "dpi": round(dpi, 3),
        "pixels": [img.width, img.height],
    }
    (out / "map-info.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def sheets_for(
    tag_map: TagMap, width: float, height: float, page: tuple[float, float], margin: float
) -> tuple[Sheet, ...]:
    """The pages' printed areas over the floor (page minus ``margin`` on each side) and their tags."""
    info = family_info(tag_map.family)
    half = info.total_width / (2.0 * info.width_at_border)
    centres = {t.id: (float(t.position[0]), float(t.position[1]), half * t.size) for t in tag_map}
    cell = (page[0] - 2 * margin, page[1] - 2 * margin)
    return tile(centres, width, height, cell, best_offset(centres, cell))


def _page_image(
    full: NDArray[np.uint8],
    sheet: Sheet,
    grid: tuple[int, int],
    page: tuple[float, float],
    margin: float,
    dpm: float,
) -> Any:
    """One page: its cell of the map, crop marks at the cell's corners, a label in the margin."""
    from PIL import Image, ImageDraw

    W, H = round(page[0] * dpm), round(page[1] * dpm)
    img = Image.new("L", (W, H), 255)
    x0, y0 = round(sheet.origin[0] * dpm), round(sheet.origin[1] * dpm)
    w, h = round(sheet.size[0] * dpm), round(sheet.size[1] * dpm)
    m = round(margin * dpm)
    # the cell may reach past the floor (the grid is shifted so that its lines miss the tags)
    ax, ay = max(0, x0), max(0, y0)
    bx, by = min(full.shape[1], x0 + w), min(full.shape[0], y0 + h)
    if bx > ax and by > ay:
        img.paste(Image.fromarray(full[ay:by, ax:bx]), (m + ax - x0, m + ay - y0))
    d = ImageDraw.Draw(img)
    tick = max(2, m * 3 // 4)
    for cx, cy in ((m, m), (m + w, m), (m, m + h), (m + w, m + h)):  # crop marks: trim, then butt
        sx = -1 if cx == m else 1
        sy = -1 if cy == m else 1
        d.line([(cx, cy + sy), (cx, cy + sy * tick)], fill=0)
        d.line([(cx + sx, cy), (cx + sx * tick, cy)], fill=0)
    r, c = (int(v) for v in sheet.name[1:].split("c"))
    nbr = {"up": (r - 1, c), "left": (r, c - 1), "right": (r, c + 1), "down": (r + 1, c)}
    near = ", ".join(f"{k} r{a}c{b}" for k, (a, b) in nbr.items() if 1 <= a <= grid[0] and 1 <= b <= grid[1])
    label = (
        f"{sheet.name} (row {r}/{grid[0]}, col {c}/{grid[1]}) x {sheet.origin[0]:.3f}..{sheet.origin[0] + sheet.size[0]:.3f}"
        f" y {sheet.origin[1]:.3f}..{sheet.origin[1] + sheet.size[1]:.3f} m, {len(sheet.tags)} tags"
    )
    d.text((m + tick, max(0, m + h + 2)), label, fill=0)  # below the printed area
    d.text((m + tick, 1), f"{sheet.name}: {near}", fill=0)  # above it: the neighbours
    return img


def write_pages(
    tag_map: TagMap,
    out: Path,
    width: float,
    height: float,
    dpm: float,
    page: tuple[float, float],
    margin: float,
) -> tuple[Sheet, ...]:
    """map-pages.pdf (one page per sheet, row-major) and the sheets they hold."""
    sheets = sheets_for(tag_map, width, height, page, margin)
    full = rasterize(tag_map, width, height, dpm)
    grid = (
        max(int(s.name[1:].split("c")[0]) for s in sheets),
        max(int(s.name.split("c")[1]) for s in sheets),
    )
    pages = [_page_image(full, s, grid, page, margin, dpm) for s in sheets]
    pages[0].save(out / "map-pages.pdf", save_all=True, append_images=pages[1:], resolution=dpm * 0.0254)
    return sheets


def _anchors(names: list[str], sigma: str, sheets: Sequence[Sheet]) -> dict[str, dict[str, float]]:
    """The prior block's ``sheets`` entries of the measured anchor sheets (tagvio map refine's gauge)."""
    try:
        mm, deg = (float(v) for v in sigma.split(","))
    except ValueError as err:
        raise TagvioError(f"--anchor-sigma {sigma!r}: expected MM,DEG (e.g. 0.2,0.02)") from err
    if not (mm > 0 and deg > 0):
        raise TagvioError(f"--anchor-sigma {sigma!r}: both must be positive")
    known = {s.name: s for s in sheets}
    for n in names:
        if n not in known or not known[n].tags:
            raise TagvioError(f"--anchor-sheet {n}: no sheet of that name with a tag wholly on it")
    entry = {
        "sigma_position_m": mm * 1e-3,
        "sigma_rotation_deg": deg,
        "sigma_tilt_deg": deg,
        "sigma_height_m": mm * 1e-3,
    }
    return {n: dict(entry) for n in names}


def main(argv: Sequence[str]) -> int:
    """CLI: tagvio mapgen --width W --height H --out DIR [--dpm N]."""
    ap = argparse.ArgumentParser(prog="tagvio mapgen", description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=float, required=True, help="floor width along map x, m")
    ap.add_argument("--height", type=float, required=True, help="floor height along map y, m")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument(
        "--dpm", type=float, default=2000.0, help="dots per metre of map.png/pdf (default 2000 = 50.8 dpi)"
    )
    ap.add_argument("--family", default=DEFAULT_FAMILY)
    ap.add_argument(
        "--sheet",
        help="also tile the map onto pages: A4, A3 or WxH (m); writes map-pages.pdf, sheets in map.yaml",
    )
    ap.add_argument(
        "--margin", type=float, default=0.01, help="unprinted page margin per side, m (default 0.01)"
    )
    ap.add_argument(
        "--anchor-sheet",
        action="append",
        default=[],
        metavar="NAME",
        help="a sheet whose pose you measure after laying it (e.g. r7c12): it fixes the map frame "
        "(its --anchor-sigma in map.yaml's prior block); repeatable",
    )
    ap.add_argument(
        "--anchor-sigma",
        default="0.2,0.02",
        metavar="MM,DEG",
        help="how well the anchor sheets are measured: position mm, rotation deg (default 0.2,0.02)",
    )
    a = ap.parse_args(list(argv))
    if a.anchor_sheet and not a.sheet:
        raise TagvioError("--anchor-sheet needs --sheet (the anchor is one of the printed sheets)")
    if a.dpm <= 0:
        raise TagvioError("--dpm must be positive")
    page = page_size(a.sheet) if a.sheet else None
    tag_map = seed_layout(a.width, a.height, a.family)
    if not len(tag_map):
        raise TagvioError(
            f"no tag fits on {a.width} x {a.height} m; the smallest printed tag is 0.0576 m wide"
        )
    info = write_outputs(tag_map, Path(a.out), a.width, a.height, a.dpm)
    if page is not None:
        sheets = write_pages(tag_map, Path(a.out), a.width, a.height, a.dpm, page, a.margin)
        # laid by hand: 5 mm / 1 deg per sheet; paper on a floor lies flat (0.02 deg tilt) and on
        # it (0.5 mm height; measured: tags tilted or lifted by corner biases otherwise cost the
        # VO, configs/maps/README.md)
        prior: dict[str, Any] = {
            "sigma_position_m": 0.005,
            "sigma_rotation_deg": 1.0,
            "sigma_tilt_deg": 0.02,
            "sigma_height_m": 0.0005,
        }
        if a.anchor_sheet:
            prior["sheets"] = _anchors(a.anchor_sheet, a.anchor_sigma, sheets)
        save_map(tag_map, Path(a.out) / "map.yaml", {"prior": prior, "sheets": [s.to_doc() for s in sheets]})
        cut = len(tag_map) - sum(len(s.tags) for s in sheets)
        print(
            f"wrote {a.out}/map-pages.pdf: {len(sheets)} pages of {page[0]:g} x {page[1]:g} m; "
            f"{cut} tags cut by a page edge lie on no sheet"
        )
    print(
        f"wrote {a.out}/map.yaml ({info['tags']} tags), map.png and map.pdf "
        f"({info['pixels'][0]} x {info['pixels'][1]} px at {a.dpm:g} dots/m = {info['dpi']} dpi)"
    )
    return 0
