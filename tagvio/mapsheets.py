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

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from tagvio.errors import MapError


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
