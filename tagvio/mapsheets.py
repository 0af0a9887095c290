"""Printed sheets of a floor map: which tags lie on which page, read from and written to map.yaml.

A map printed on pages (``tagvio mapgen --sheet A4``) is laid sheet by sheet: the tags of
one sheet keep their relative poses up to the printer's accuracy, while a sheet as a whole
lies wherever the person laying it put it. The map file records this as::

    sheets:
      - {name: r1c2, origin: [0.2, 0.0], size: [0.2, 0.287], tags: [1000, 1001, 400]}

origin and size: the sheet's printed area on the floor (m, map x, y). A tag cut by a sheet
edge lies on no sheet (listed nowhere); refinement treats it as a free tag.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.errors import MapError
from tagvio.tagmap import Tag, TagMap, build_map


@dataclass(frozen=True)
class Sheet:
    """One printed page: its name (row/column label), area on the floor and the tags wholly on it."""

    name: str
    tags: tuple[int, ...]
    origin: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.0, 0.0)

    def to_doc(self) -> dict[str, Any]:
        """The map.yaml entry."""
        return {
            "name": self.name,
            "origin": [round(v, 6) for v in self.origin],
            "size": [round(v, 6) for v in self.size],
            "tags": list(self.tags),
        }

    def contains(self, x: float, y: float) -> bool:
        """Whether the floor point (x, y) lies on this page (a tag cut by its edge: its centre)."""
        return (
            self.origin[0] <= x < self.origin[0] + self.size[0]
            and self.origin[1] <= y < self.origin[1] + self.size[1]
        )


def _pair(v: Any, what: str) -> tuple[float, float]:
    if v is None:
        return (0.0, 0.0)
    if not isinstance(v, list | tuple) or len(v) != 2 or not all(isinstance(a, int | float) for a in v):
        raise ValueError(f"{what} must be [x, y] in metres, got {v!r}")
    return float(v[0]), float(v[1])


def sheets_from_doc(doc: Any, source: str, known_ids: Iterable[int]) -> tuple[Sheet, ...]:
    """The ``sheets`` block of a map document (empty when absent).

    Raises:
        MapError: a malformed entry, an id not in the map, or a tag on two sheets.
    """
    if doc is None:
        return ()
    if not isinstance(doc, list):
        raise MapError(f"{source}: 'sheets' must be a list of {{name, origin, size, tags}}")
    known = set(known_ids)
    seen: dict[int, str] = {}
    out = []
    for i, e in enumerate(doc):
        where = f"{source}: sheets[{i}]"
        if not isinstance(e, dict) or not isinstance(e.get("tags"), list):
            raise MapError(f"{where}: expected a mapping with name and a list of tag ids")
        name = str(e.get("name", f"sheet{i}"))
        ids = e["tags"]
        if not all(isinstance(t, int) and not isinstance(t, bool) for t in ids):
            raise MapError(f"{where} ({name}): tags must be integer ids")
        for t in ids:
            if t not in known:
                raise MapError(f"{where} ({name}): tag {t} is not in the map")
            if t in seen:
                raise MapError(f"{where} ({name}): tag {t} is already on sheet {seen[t]}")
            seen[t] = name
        try:
            origin, size = _pair(e.get("origin"), "origin"), _pair(e.get("size"), "size")
        except ValueError as err:
            raise MapError(f"{where} ({name}): {err}") from err
        out.append(Sheet(name=name, tags=tuple(ids), origin=origin, size=size))
    return tuple(out)


PAGES: dict[str, tuple[float, float]] = {"A4": (0.210, 0.297), "A3": (0.297, 0.420)}
"""Paper sizes (portrait width, height in m)."""


def page_size(spec: str) -> tuple[float, float]:
    """``A4`` | ``A3`` | ``WxH`` (metres, e.g. ``0.3x0.45``) -> (width, height) in m."""
    if spec.upper() in PAGES:
        return PAGES[spec.upper()]
    try:
        w, h = (float(v) for v in spec.lower().split("x"))
    except ValueError as err:
        raise MapError(f"sheet {spec!r}: expected A4, A3 or WxH in metres (e.g. 0.3x0.45)") from err
    if not (0 < w < 10 and 0 < h < 10):
        raise MapError(f"sheet {spec!r}: width and height must be positive metres")
    return w, h


def _cuts(c: NDArray[np.float64], cell: tuple[float, float], off: tuple[float, float]) -> int:
    """How many tags (rows x, y, half width) a grid of ``cell`` shifted back by ``off`` cuts."""
    n = 0
    for a, (w, o) in enumerate(zip(cell, off, strict=True)):
        lo = np.floor((c[:, a] - c[:, 2] + o) / w + 1e-9)
        hi = np.floor((c[:, a] + c[:, 2] + o) / w - 1e-9)
        n += int((lo != hi).sum())
    return n


def best_offset(
    centres: dict[int, tuple[float, float, float]], cell: tuple[float, float], steps: int = 40
) -> tuple[float, float]:
    """The grid shift (0 <= off < cell) that cuts the fewest tags (a search over steps x steps shifts)."""
    c = np.array(list(centres.values())).reshape(-1, 3)
    cands = [(i * cell[0] / steps, j * cell[1] / steps) for i in range(steps) for j in range(steps)]
    return min(cands, key=lambda o: (_cuts(c, cell, o), o))


def tile(
    centres: dict[int, tuple[float, float, float]],
    width: float,
    height: float,
    cell: tuple[float, float],
    offset: tuple[float, float] = (0.0, 0.0),
) -> tuple[Sheet, ...]:
    """Cut a W x H floor into a grid of cells (the printed area of a page), row-major.

    Args:
        centres: per tag id its centre (x, y) and half printed width (m).
        width: the floor along map x (m).
        height: the floor along map y (m).
        cell: printed area of one page (m).
        offset: the grid starts at (-offset) so that its lines miss the tags (best_offset).

    Returns:
        The sheets named ``r<row>c<col>`` (1-based), each with the tags wholly inside it
        (origin and size: the part of the cell on the floor); a tag cut by an edge is on none.
    """
    cw, ch = cell
    if cw <= 0 or ch <= 0:
        raise MapError(f"printable area {cw} x {ch} m: the margins leave nothing of the page")
    ox, oy = offset
    nx, ny = math.ceil((width + ox) / cw - 1e-9), math.ceil((height + oy) / ch - 1e-9)
    out = []
    for r in range(ny):
        for c in range(nx):
            x0, y0 = c * cw - ox, r * ch - oy
            ids = tuple(
                sorted(
                    t
                    for t, (x, y, half) in centres.items()
                    if x0 - 1e-9 <= x - half
                    and x + half <= x0 + cw + 1e-9
                    and y0 - 1e-9 <= y - half
                    and y + half <= y0 + ch + 1e-9
                )
            )
            out.append(Sheet(name=f"r{r + 1}c{c + 1}", tags=ids, origin=(x0, y0), size=(cw, ch)))
    return tuple(out)


def misprint(
    tag_map: TagMap,
    sheets: Iterable[Sheet],
    rng: np.random.Generator,
    *,
    shift_m: tuple[float, float] = (0.002, 0.010),
    rotation_deg: float = 0.5,
    scaled: str | None = None,
    scale: float = 1.005,
    anchors: dict[str, tuple[float, float]] | None = None,
) -> tuple[TagMap, dict[str, dict[str, float]]]:
    """The map as a person lays its printed sheets: each sheet shifted and rotated, one scaled.

    Each sheet moves rigidly about its centre: a shift of uniform length in ``shift_m`` in a
    uniform direction on the floor, a rotation about the floor normal uniform in
    +-``rotation_deg``; sheet ``scaled`` is also printed ``scale`` times too large about its
    centre. A tag on no sheet (cut by an edge) moves with the sheet its centre lies on.
    ``anchors``: sheets whose pose the person measured, name -> (position sigma m, rotation
    sigma deg): such a sheet lies where the map says up to that measurement error (normal,
    per axis) instead; the other sheets get the same errors as without anchors.
    Returns the laid map and, per sheet, the error applied (dx, dy m; rot deg; scale).
    """
    sheets = list(sheets)
    anchors = anchors or {}
    applied: dict[str, dict[str, float]] = {}
    moves: list[tuple[Sheet, NDArray[np.float64]]] = []
    draws = [(rng.uniform(*shift_m), rng.uniform(0, 2 * math.pi), rng.uniform(-1, 1)) for _ in sheets]
    for s, (d, a, u) in zip(sheets, draws, strict=True):
        dx, dy, th = d * math.cos(a), d * math.sin(a), math.radians(u * rotation_deg)
        if s.name in anchors:  # drawn after the others': their errors do not depend on the anchors
            sp, sr = anchors[s.name]
            dx, dy, th = float(rng.normal(0, sp)), float(rng.normal(0, sp)), math.radians(rng.normal(0, sr))
        k = scale if s.name == scaled else 1.0
        c = np.array([s.origin[0] + s.size[0] / 2, s.origin[1] + s.size[1] / 2, 0.0])
        R = np.array([[math.cos(th), -math.sin(th), 0.0], [math.sin(th), math.cos(th), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c + np.array([dx, dy, 0.0]) - k * (R @ c)
        T[:3, :3] *= k  # similarity; positions only (a tag's rotation takes R)
        moves.append((s, T))
        applied[s.name] = {"dx_m": dx, "dy_m": dy, "rot_deg": math.degrees(th), "scale": k}
    owner = {t: (s, T) for s, T in moves for t in s.tags}
    tags = []
    for tag in tag_map:
        s_T = owner.get(tag.id) or next(
            ((s, T) for s, T in moves if s.contains(tag.position[0], tag.position[1])), None
        )
        if s_T is None:
            tags.append(tag)
            continue
        T = s_T[1]
        k = float(np.linalg.norm(T[:3, 0]))
        R = T[:3, :3] / k
        pose = np.eye(4)
        pose[:3, :3] = R @ tag.T_WA[:3, :3]
        pose[:3, 3] = T[:3, :3] @ tag.position + T[:3, 3]
        tags.append(Tag(id=tag.id, size=tag.size * k, T_WA=pose))
    return build_map(tags, family=tag_map.family, frame=tag_map.frame, source="misprint"), applied
