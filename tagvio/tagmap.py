"""Tag maps: which tag is where (T_WA per tag), loaded from the native or the seed format.

Native format (DESIGN.md section 6)::

    tagvio_map: 1
    family: tagStandard41h12
    frame: local_frd            # or ned
    tags:
      - {id: 0, size: 0.256, position: [0.256, 0.256, 0.0], rotation: [1, 0, 0, 0]}

Optional blocks after the tags (MAP_EXTRA_KEYS: ``prior``, ``sheets``, ``provenance``; see
configs/maps/README.md) say how the map is laid, printed and was refined; load_map_doc
returns them and save_map writes them. Of them, the loaders take one thing into the tags: a
refined map's per-tag position sigma (``Tag.sigma_m``, from ``provenance``; see map_sigmas).

The seed's ``apriltag_virtual_map.yaml`` (a ROS 2 parameter file with ``tag_ids`` and
``tags_locations_XL/L/M/S``) is detected by its ``ros__parameters`` key. Its tags lie on
z = 0 with identity rotation and their sizes follow from the id ranges.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from tagvio.errors import MapError
from tagvio.geometry import apply, pq_from_transform, quat_canonical, transform_from_pq
from tagvio.tagfamily import DEFAULT_FAMILY, FAMILIES

MapFrame = Literal["local_frd", "ned"]
# libyaml's safe loader/dumper when PyYAML was built with it: 7x faster on a 10k-tag map
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
MAP_FRAMES: Final[tuple[str, ...]] = ("local_frd", "ned")
MAP_EXTRA_KEYS: Final[tuple[str, ...]] = ("prior", "sheets", "provenance")
"""Optional native-map blocks besides the tags: how the map is laid, printed and was refined."""

SEED_CLASSES: Final[tuple[tuple[str, int, float], ...]] = (
    ("XL", 0, 0.256),
    ("L", 100, 0.128),
    ("M", 400, 0.064),
    ("S", 1000, 0.032),
)
"""Seed size classes: (name, first id, tag size in m); a class runs up to the next base."""


def seed_size_class(tag_id: int) -> str:
    """Seed size-class name of an id: XL 0-99, L 100-399, M 400-999, S >= 1000."""
    if tag_id < 0:
        raise MapError(f"negative tag id {tag_id}")
    name = SEED_CLASSES[0][0]
    for cls, base, _ in SEED_CLASSES:
        if tag_id >= base:
            name = cls
    return name


def seed_size_for_id(tag_id: int) -> float:
    """Seed tag size in metres for an id (0.256 / 0.128 / 0.064 / 0.032)."""
    cls = seed_size_class(tag_id)
    return next(size for name, _, size in SEED_CLASSES if name == cls)


def tag_corners_local(size: float) -> NDArray[np.float64]:
    """The 4 corners of a tag in its own frame A, in the AprilTag C library's ``det->p`` order.

    The library projects (-1, 1), (1, 1), (1, -1), (-1, -1) through the tag homography,
    in a frame with x right and y down: bottom-left, bottom-right, top-right, top-left,
    counter-clockwise as seen in the image. Shape (4, 3), z = 0.
    """
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Tag:
    """One tag of a map: id, size (black border edge, m) and its pose T_WA in the map frame.

    ``sigma_m``: how far off its place the tag may lie beside the map's best-known tags
    (1-sigma, m), or None when the map does not say (every tag is then as good as the next).
    A refined map says it (map_sigmas), and multitag weighs each tag's corners by it: there a
    tag the refining flight never saw keeps its nominal place, millimetres off, beside tags
    known to 0.2 mm.
    """

    id: int
    size: float
    T_WA: NDArray[np.float64] = field(repr=False)
    sigma_m: float | None = None

    @property
    def position(self) -> NDArray[np.float64]:
        """Tag centre in the map frame (3,)."""
        return self.T_WA[:3, 3]

    @property
    def rotation(self) -> NDArray[np.float64]:
        """Tag orientation in the map frame as [w, x, y, z]."""
        return pq_from_transform(self.T_WA)[1]

    def corners_world(self) -> NDArray[np.float64]:
        """The 4 corners in the map frame (4, 3), in the C library's order."""
        return apply(self.T_WA, tag_corners_local(self.size))


@dataclass(frozen=True)
class TagMap:
    """A set of tags with unique ids, their family and the frame their poses are given in."""

    family: str
    frame: MapFrame
    tags: Mapping[int, Tag]
    source: str = "<memory>"

    def __len__(self) -> int:
        return len(self.tags)

    def __contains__(self, tag_id: object) -> bool:
        return tag_id in self.tags

    def __iter__(self) -> Iterator[Tag]:
        return iter(self.tags.values())

    def get(self, tag_id: int) -> Tag | None:
        """The tag with this id, or None (O(1))."""
        return self.tags.get(tag_id)

    def corners_world(self, tag_id: int) -> NDArray[np.float64]:
        """World corners of one tag (4, 3); KeyError for an id not in the map."""
        return self.tags[tag_id].corners_world()

    def ids(self) -> list[int]:
        """Sorted ids."""
        return sorted(self.tags)

    def extent(self) -> NDArray[np.float64]:
        """[[xmin, ymin, zmin], [xmax, ymax, zmax]] of the tag centres."""
        if not self.tags:
            return np.zeros((2, 3))
        c = np.array([t.position for t in self.tags.values()])
        return np.array([c.min(axis=0), c.max(axis=0)])

    def counts_by_size(self) -> dict[str, int]:
        """Number of tags per size, keyed by the size formatted as in ``map info``."""
        out: dict[str, int] = {}
        for t in sorted(self.tags.values(), key=lambda t: -t.size):
            key = f"{t.size:g}"
            out[key] = out.get(key, 0) + 1
        return out


def build_map(
    tags: Iterable[Tag], *, family: str = DEFAULT_FAMILY, frame: str = "local_frd", source: str = "<memory>"
) -> TagMap:
    """Validate and assemble a TagMap (unique ids, positive finite sizes, known family/frame)."""
    if family not in FAMILIES:
        raise MapError(f"{source}: unknown tag family {family!r}; expected one of {', '.join(FAMILIES)}")
    if frame not in MAP_FRAMES:
        raise MapError(f"{source}: unknown frame {frame!r}; expected one of {', '.join(MAP_FRAMES)}")
    by_id: dict[int, Tag] = {}
    for t in tags:
        if t.id in by_id:
            raise MapError(f"{source}: duplicate tag id {t.id}")
        by_id[t.id] = t
    return TagMap(family=family, frame=frame, tags=by_id, source=source)  # type: ignore[arg-type]


def _finite_floats(value: Any, n: int, what: str) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise ValueError(f"{what} must be a list of {n} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{what} must hold numbers, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{what} holds a non-finite value {v!r}")
        out.append(float(v))
    return out


def tag_from_entry(entry: Any, index: int, source: str) -> Tag:
    """One native map entry {id, size, position, rotation [w, x, y, z]} as a Tag; MapError naming it."""
    where = f"{source}: tags[{index}]"
    if not isinstance(entry, dict):
        raise MapError(f"{where}: expected a mapping with id, size, position, rotation")
    tid = entry.get("id")
    if isinstance(tid, bool) or not isinstance(tid, int) or tid < 0:
        raise MapError(f"{where}: id must be a non-negative integer, got {tid!r}")
    where = f"{source}: tags[{index}] (id {tid})"
    size = entry.get("size")
    if isinstance(size, bool) or not isinstance(size, int | float) or not math.isfinite(size) or size <= 0:
        raise MapError(f"{where}: size must be a positive number of metres, got {size!r}")
    try:
        p = _finite_floats(entry.get("position"), 3, "position")
        q = _finite_floats(entry.get("rotation", [1.0, 0.0, 0.0, 0.0]), 4, "rotation [w, x, y, z]")
        qn = quat_canonical(q)
    except ValueError as err:
        raise MapError(f"{where}: {err}") from err
    return Tag(id=tid, size=float(size), T_WA=transform_from_pq(p, qn))


def _load_native(doc: dict[str, Any], source: str) -> TagMap:
    version = doc.get("tagvio_map")
    if version != 1:
        raise MapError(f"{source}: unsupported tagvio_map version {version!r}; expected 1")
    tags_doc = doc.get("tags")
    if not isinstance(tags_doc, list):
        raise MapError(f"{source}: 'tags' must be a list of tag entries")
    tags = [tag_from_entry(e, i, source) for i, e in enumerate(tags_doc)]
    return build_map(
        tags,
        family=str(doc.get("family", DEFAULT_FAMILY)),
        frame=str(doc.get("frame", "local_frd")),
        source=source,
    )


def find_ros_parameters(doc: Any) -> dict[str, Any] | None:
    """The ``ros__parameters`` mapping of a ROS 2 parameter file (first node), or None."""
    if not isinstance(doc, dict):
        return None
    if isinstance(doc.get("ros__parameters"), dict):
        return doc["ros__parameters"]
    for value in doc.values():
        if isinstance(value, dict) and isinstance(value.get("ros__parameters"), dict):
            return value["ros__parameters"]
    return None


def _load_seed(params: dict[str, Any], source: str) -> TagMap:
    tag_ids = params.get("tag_ids")
    if not isinstance(tag_ids, list):
        raise MapError(f"{source}: seed map without a 'tag_ids' list")
    tags: list[Tag] = []
    for cls, base, size in SEED_CLASSES:
        key = f"tags_locations_{cls}"
        flat = params.get(key, [])
        if not isinstance(flat, list) or len(flat) % 2:
            raise MapError(f"{source}: {key} must be a flat list [x0, y0, x1, y1, ...] of even length")
        for k in range(len(flat) // 2):
            tid = base + k
            try:
                x, y = _finite_floats(flat[2 * k : 2 * k + 2], 2, f"{key}[{2 * k}:{2 * k + 2}]")
            except ValueError as err:
                raise MapError(f"{source}: tag id {tid}: {err}") from err
            tags.append(Tag(id=tid, size=size, T_WA=transform_from_pq([x, y, 0.0], [1.0, 0.0, 0.0, 0.0])))
    located = [t.id for t in tags]
    if sorted(set(tag_ids)) != sorted(tag_ids):
        dup = sorted({i for i in tag_ids if tag_ids.count(i) > 1})
        raise MapError(f"{source}: duplicate tag id(s) in tag_ids: {dup[:10]}")
    if sorted(tag_ids) != located:
        missing = sorted(set(located) - set(tag_ids))
        extra = sorted(set(tag_ids) - set(located))
        raise MapError(
            f"{source}: tag_ids ({len(tag_ids)}) and tags_locations_* ({len(located)}) disagree: "
            f"located but not listed {missing[:10]}, listed but without a location {extra[:10]}"
        )
    return build_map(tags, family=DEFAULT_FAMILY, frame="local_frd", source=source)


def parse_map(doc: Any, source: str = "<memory>") -> TagMap:
    """Build a TagMap from a parsed YAML document (native or seed format)."""
    if not isinstance(doc, dict):
        raise MapError(f"{source}: a map file must be a YAML mapping")
    seed = find_ros_parameters(doc)
    if seed is not None:
        return _load_seed(seed, source)
    if "tagvio_map" in doc:
        return _load_native(doc, source)
    raise MapError(f"{source}: neither a tagvio map (tagvio_map: 1) nor a seed map (ros__parameters)")


def load_map(path: str | Path) -> TagMap:
    """Load a map file; MapError names the file and the offending entry."""
    return load_map_doc(path)[0]


def load_map_doc(path: str | Path) -> tuple[TagMap, dict[str, Any]]:
    """A map file's TagMap and its blocks besides the tags (``prior``, ``sheets``, ``provenance``).

    Those blocks describe how the map was printed, laid or refined; no service needs them
    to use the map, which is why load_map ignores them.
    """
    p = Path(path)
    try:
        doc = yaml.load(p.read_text(), Loader=_YAML_LOADER)
    except OSError as err:
        raise MapError(f"{p}: cannot read map file: {err.strerror}") from err
    except yaml.YAMLError as err:
        raise MapError(f"{p}: not valid YAML: {err}") from err
    tag_map = parse_map(doc, str(p))
    extra = {k: doc[k] for k in MAP_EXTRA_KEYS if k in doc}
    sigmas = map_sigmas(tag_map, extra, str(p))
    if sigmas:
        tags = {tid: replace(t, sigma_m=sigmas[tid]) for tid, t in tag_map.tags.items()}
        tag_map = replace(tag_map, tags=tags)
    return tag_map, extra


# the prior's default position sigma (per axis, m) of a tag as laid: what services.estimator.maprefine assumes
DEFAULT_PRIOR_SIGMA_M: Final = 0.005


def _sigma(v: Any, where: str) -> float:
    """A prior's sigma_position_m as metres; MapError naming ``where`` if it is none."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x >= 0):
        raise MapError(f"{where}: sigma_position_m must be a number of metres >= 0, got {v!r}")
    return x


def map_sigmas(tag_map: TagMap, extra: Mapping[str, Any], source: str = "<memory>") -> dict[int, float]:
    """How far off each tag of a refined map may lie (m, 1-sigma), from its blocks; {} if not refined.

    A map with a ``provenance`` block (``tagvio map refine``) knows two kinds of tags:
    - 0 for those it solved (``provenance.tags``) and for the unseen tags of the sheets it
      solved (``provenance.sheets``: they are printed on them). Their posterior sigmas
      (0.1-0.5 mm) are mostly the map frame's uncertainty, which all of them share and which
      no weighting of the tags in view removes; counted, they shifted the weight onto the
      tags nearest the anchor (TagSLAM test_17: the anchor 0.1 mm, the two others 0.46 mm).
    - Its prior sigma for a tag it never saw: the refinement left it at its nominal place
      (``prior.tags[id]``, else ``prior.sheets[its sheet]``, else ``prior.sigma_position_m``).
    """
    prov = extra.get("provenance")
    if not isinstance(prov, Mapping) or not isinstance(prov.get("tags"), Mapping):
        return {}
    got = extra.get("prior")
    prior: Mapping[str, Any] = got if isinstance(got, Mapping) else {}
    sheet_of: dict[int, str] = {}
    try:
        solved = {int(k) for k in prov["tags"]}
        for sh in extra.get("sheets") or []:
            if isinstance(sh, Mapping):
                for tid in sh.get("tags") or []:
                    sheet_of[int(tid)] = str(sh.get("name"))
    except (TypeError, ValueError) as err:
        raise MapError(f"{source}: provenance.tags and sheets must list integer tag ids: {err}") from err
    solved_sheets = {str(k) for k in (prov.get("sheets") or {})}
    where = f"{source}: prior"
    default = _sigma(prior.get("sigma_position_m", DEFAULT_PRIOR_SIGMA_M), where)
    tag_prior = prior.get("tags") or {}
    sheet_prior = prior.get("sheets") or {}
    out: dict[int, float] = {}
    for tid in tag_map.tags:
        sheet = sheet_of.get(tid)
        own = tag_prior.get(tid, tag_prior.get(str(tid)))
        if tid in solved or sheet in solved_sheets:
            out[tid] = 0.0
        elif isinstance(own, Mapping) and "sigma_position_m" in own:
            out[tid] = _sigma(own["sigma_position_m"], f"{where}.tags.{tid}")
        elif (
            sheet is not None
            and isinstance(sheet_prior.get(sheet), Mapping)
            and "sigma_position_m" in sheet_prior[sheet]
        ):
            out[tid] = _sigma(sheet_prior[sheet]["sigma_position_m"], f"{where}.sheets.{sheet}")
        else:
            out[tid] = default
    return out


def map_to_doc(tag_map: TagMap) -> dict[str, Any]:
    """The native YAML document of a map (ids ascending)."""
    tags = []
    for tid in tag_map.ids():
        t = tag_map.tags[tid]
        p, q = pq_from_transform(t.T_WA)
        tags.append(
            {
                "id": tid,
                "size": round(t.size, 9),
                "position": [round(float(v), 9) for v in p],
                "rotation": [round(float(v), 12) for v in q],
            }
        )
    return {"tagvio_map": 1, "family": tag_map.family, "frame": tag_map.frame, "tags": tags}


def save_map(tag_map: TagMap, path: str | Path, extra: Mapping[str, Any] | None = None) -> None:
    """Write a map in the native format, one tag per line (flow style per entry).

    ``extra``: blocks of MAP_EXTRA_KEYS written after the tags (block style, leaves in flow).
    """
    unknown = set(extra or {}) - set(MAP_EXTRA_KEYS)
    if unknown:
        raise MapError(f"unknown map block(s) {sorted(unknown)}; expected {', '.join(MAP_EXTRA_KEYS)}")
    doc = map_to_doc(tag_map)
    lines = [
        "tagvio_map: 1",
        f"family: {doc['family']}",
        f"frame: {doc['frame']}",
        "tags:",
    ]
    lines += [
        "  - " + yaml.dump(t, Dumper=_YAML_DUMPER, default_flow_style=True, width=1000).strip()
        for t in doc["tags"]
    ]
    for key in MAP_EXTRA_KEYS:
        if extra and key in extra:
            block = {key: extra[key]}
            lines.append(
                yaml.dump(
                    block, Dumper=_YAML_DUMPER, default_flow_style=None, sort_keys=False, width=120
                ).rstrip()
            )
    Path(path).write_text("\n".join(lines) + "\n")


def map_info(tag_map: TagMap) -> dict[str, Any]:
    """The ``tagvio map info --json`` summary."""
    return {
        "family": tag_map.family,
        "frame": tag_map.frame,
        "count": len(tag_map),
        "by_size": tag_map.counts_by_size(),
        "extent": [[round(float(v), 6) for v in row] for row in tag_map.extent()],
    }
