"""msgspec Structs of tagvio.Detections/1 as tagvio/schema.py specifies it (bench_wire only).

Finite floats (NaN and inf fail both bounds), fixed-length vectors, bounded lists and
strings, optional fields as in the spec; unknown fields are ignored (the spec's forward
compatibility). No ``from __future__ import annotations``: msgspec reads these at runtime.
"""

from typing import Annotated

import msgspec

Finite = Annotated[float, msgspec.Meta(ge=-1.7e308, le=1.7e308)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=1.7e308)]
Count = Annotated[int, msgspec.Meta(ge=0)]
Vec2 = Annotated[list[Finite], msgspec.Meta(min_length=2, max_length=2)]
Vec3 = Annotated[list[Finite], msgspec.Meta(min_length=3, max_length=3)]
Vec4 = Annotated[list[Finite], msgspec.Meta(min_length=4, max_length=4)]
Quad = Annotated[list[Vec2], msgspec.Meta(min_length=4, max_length=4)]


class TagPose(msgspec.Struct):
    """One T_CA solution."""

    p: Vec3
    q: Vec4
    reproj_err_px: NonNeg


class Tag(msgspec.Struct):
    """One detected tag."""

    id: Count
    hamming: Annotated[int, msgspec.Meta(ge=0, le=64)]
    decision_margin: Finite
    center_px: Vec2
    corners_px: Quad
    corners_undist_px: Quad
    size_m: NonNeg | None = None
    family: Annotated[str, msgspec.Meta(max_length=64)] | None = None
    poses: Annotated[list[TagPose], msgspec.Meta(max_length=2)] | None = None
    ambiguity_ratio: NonNeg | None = None


class Detections(msgspec.Struct):
    """tagvio.Detections/1."""

    schema: Annotated[str, msgspec.Meta(max_length=64)]
    stamp_ns: Count
    seq: Count
    source: Annotated[str, msgspec.Meta(max_length=128)]
    camera: Annotated[str, msgspec.Meta(max_length=64)]
    family: Annotated[str, msgspec.Meta(max_length=64)]
    tags: Annotated[list[Tag], msgspec.Meta(max_length=2000)]
    detector_ms: NonNeg
    frame_seq: Count | None = None
    width: Annotated[int, msgspec.Meta(ge=1)] | None = None
    height: Annotated[int, msgspec.Meta(ge=1)] | None = None
    unknown_ids: Annotated[list[Count], msgspec.Meta(max_length=2000)] | None = None
