"""The wire contract: one spec per message, the source of the validator and the JSON Schemas.

Both the fast validator and the JSON Schema files in ``schemas/`` derive from these specs.

A spec is a tree of small nodes; ``check`` walks a decoded msgpack value and raises
WireError with the path of the first bad field; ``json`` gives the JSON Schema. Checking
is plain Python on plain values: a 30-tag Detections message validates in well under a
millisecond (``make bench`` measures it), where a generic JSON Schema validator costs ~10x.

Run ``python -m tagvio.schema schemas/`` to rewrite the JSON files and the compiled fast
path's source (tagvio/schema_fast.pyx); tests check that the files in the repository match
the specs.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagvio.errors import WireError

_NUM = (int, float)


class Node:
    """A value spec: validates a decoded value and describes itself as JSON Schema."""

    def check(self, value: Any, path: str) -> None:  # pragma: no cover - abstract
        """Raise WireError if ``value`` does not match."""
        raise NotImplementedError

    def json(self) -> dict[str, Any]:  # pragma: no cover - abstract
        """JSON Schema of this node."""
        raise NotImplementedError


def _fail(path: str, expected: str, value: Any) -> WireError:
    shown = repr(value)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return WireError(f"{path}: expected {expected}, got {shown}", kind="invalid")


@dataclass(frozen=True)
class Int(Node):
    """An integer within [lo, hi]."""

    lo: int | None = None
    hi: int | None = None
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not int:
            raise _fail(path, "an integer", value)
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise _fail(path, f"an integer in [{self.lo}, {self.hi}]", value)

    def json(self) -> dict[str, Any]:
        """See Node."""
        out: dict[str, Any] = {"type": "integer"}
        if self.lo is not None:
            out["minimum"] = self.lo
        if self.hi is not None:
            out["maximum"] = self.hi
        if self.doc:
            out["description"] = self.doc
        return out


@dataclass(frozen=True)
class Float(Node):
    """A number (int accepted); finite unless ``nan_ok`` (NaN means 'unknown' where allowed)."""

    lo: float | None = None
    hi: float | None = None
    nan_ok: bool = False
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        t = type(value)
        if t is not float and t is not int:
            raise _fail(path, "a number", value)
        if not math.isfinite(value):
            if self.nan_ok and value != value:
                return
            raise _fail(path, "a finite number", value)
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise _fail(path, f"a number in [{self.lo}, {self.hi}]", value)

    def json(self) -> dict[str, Any]:
        """See Node."""
        out: dict[str, Any] = {"type": "number"}
        if self.lo is not None:
            out["minimum"] = self.lo
        if self.hi is not None:
            out["maximum"] = self.hi
        desc = self.doc + (" NaN allowed (unknown)." if self.nan_ok else "")
        if desc.strip():
            out["description"] = desc.strip()
        return out


@dataclass(frozen=True)
class Str(Node):
    """A string of bounded length."""

    max_len: int = 256
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not str or len(value) > self.max_len:
            raise _fail(path, f"a string of at most {self.max_len} characters", value)

    def json(self) -> dict[str, Any]:
        """See Node."""
        out: dict[str, Any] = {"type": "string", "maxLength": self.max_len}
        if self.doc:
            out["description"] = self.doc
        return out


@dataclass(frozen=True)
class Bool(Node):
    """A boolean."""

    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not bool:
            raise _fail(path, "a boolean", value)

    def json(self) -> dict[str, Any]:
        """See Node."""
        return {"type": "boolean", **({"description": self.doc} if self.doc else {})}


@dataclass(frozen=True)
class Bytes(Node):
    """A msgpack ``bin`` (raw image or JPEG bytes). JSON Schema has no bytes type: described."""

    max_len: int = 64 * 1024 * 1024
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if not isinstance(value, bytes | bytearray | memoryview) or len(value) > self.max_len:
            raise _fail(path, f"binary data of at most {self.max_len} bytes", type(value).__name__)

    def json(self) -> dict[str, Any]:
        """See Node."""
        return {"description": f"msgpack bin. {self.doc}".strip(), "x-msgpack": "bin"}


@dataclass(frozen=True)
class Enum(Node):
    """One of a closed set of strings."""

    values: tuple[str, ...]
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if value not in self.values or type(value) is not str:
            raise _fail(path, f"one of {list(self.values)}", value)

    def json(self) -> dict[str, Any]:
        """See Node."""
        return {"enum": list(self.values), **({"description": self.doc} if self.doc else {})}


@dataclass(frozen=True)
class Vec(Node):
    """A list of exactly ``n`` numbers (finite unless ``nan_ok``)."""

    n: int
    nan_ok: bool = False
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not list or len(value) != self.n:
            raise _fail(path, f"a list of {self.n} numbers", value)
        for v in value:
            t = type(v)
            if t is not float and t is not int:
                raise _fail(path, f"a list of {self.n} numbers", value)
            # v - v == 0 holds exactly for finite numbers (inf - inf and NaN - NaN are NaN)
            if v - v != 0 and not (self.nan_ok and v != v):
                raise _fail(path, f"a list of {self.n} finite numbers", value)

    def json(self) -> dict[str, Any]:
        """See Node."""
        desc = self.doc + (" NaN allowed (unknown)." if self.nan_ok else "")
        out: dict[str, Any] = {
            "type": "array",
            "items": {"type": "number"},
            "minItems": self.n,
            "maxItems": self.n,
        }
        if desc.strip():
            out["description"] = desc.strip()
        return out


@dataclass(frozen=True)
class List(Node):
    """A list of items of one spec, at most ``max_len`` long."""

    item: Node
    max_len: int = 10_000
    min_len: int = 0
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not list or not self.min_len <= len(value) <= self.max_len:
            raise _fail(path, f"a list of {self.min_len}..{self.max_len} items", value)
        item = self.item
        for i, v in enumerate(value):
            item.check(v, f"{path}[{i}]")

    def json(self) -> dict[str, Any]:
        """See Node."""
        out: dict[str, Any] = {"type": "array", "items": self.item.json(), "maxItems": self.max_len}
        if self.min_len:
            out["minItems"] = self.min_len
        if self.doc:
            out["description"] = self.doc
        return out


@dataclass(frozen=True)
class Dict(Node):
    """A map from strings to values of one spec (counters, rates)."""

    value: Node
    max_len: int = 1000
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not dict or len(value) > self.max_len:
            raise _fail(path, f"a map of at most {self.max_len} entries", value)
        for k, v in value.items():
            if type(k) is not str:
                raise _fail(path, "string keys", k)
            self.value.check(v, f"{path}.{k}")

    def json(self) -> dict[str, Any]:
        """See Node."""
        out: dict[str, Any] = {"type": "object", "additionalProperties": self.value.json()}
        if self.doc:
            out["description"] = self.doc
        return out


@dataclass(frozen=True)
class Obj(Node):
    """A map with required and optional named fields; unknown fields are allowed (forward compat)."""

    required: Mapping[str, Node]
    optional: Mapping[str, Node] = field(default_factory=dict)
    doc: str = ""

    def check(self, value: Any, path: str) -> None:
        """See Node."""
        if type(value) is not dict:
            raise _fail(path, "a map", value)
        for name, spec in self.required.items():
            if name not in value:
                raise WireError(f"{path}.{name}: missing required field", kind="invalid")
            spec.check(value[name], f"{path}.{name}")
        for name, spec in self.optional.items():
            v = value.get(name)
            if v is not None:
                spec.check(v, f"{path}.{name}")

    def json(self) -> dict[str, Any]:
        """See Node."""
        props = {k: v.json() for k, v in self.required.items()}
        props.update({k: {"anyOf": [v.json(), {"type": "null"}]} for k, v in self.optional.items()})
        out: dict[str, Any] = {"type": "object", "required": list(self.required), "properties": props}
        if self.doc:
            out["description"] = self.doc
        return out


# --- the fast path -----------------------------------------------------------------------
#
# ``check`` above is the reference: readable, and it names the first bad field. For the
# per-frame path each message spec is also written out as a straight-line function that
# only answers "valid or not" (no error strings, no method calls per node); wire.validate
# runs it first and calls ``check`` only for a message it rejects, to produce the error.
# The functions are Cython-compiled (tagvio/schema_fast.pyx, generated by fast_source and
# built by pip with the other kernels): the same code runs 4.3x faster compiled than run by
# the interpreter (263 -> 62 us for a 53-tag Detections, 2026-12-18), which a Detections
# received from another process pays every frame. tests/core/test_wire.py and the fuzz
# tests check that the predicates and ``check`` always agree.


class _Emitter:
    """Generates the body of a validity predicate for one spec tree."""

    def __init__(self, consts: dict[str, str]) -> None:
        self.lines: list[str] = []
        self.consts = consts  # module-level constants of the generated source: name -> literal
        self._n = 0

    def var(self, stem: str) -> str:
        self._n += 1
        return f"{stem}{self._n}"

    def const(self, values: frozenset[str]) -> str:
        name = f"_C{len(self.consts) + 1}"
        self.consts[name] = f"frozenset({sorted(values)!r})"
        return name

    def out(self, ind: int, line: str) -> None:
        self.lines.append("    " * ind + line)

    def num(self, v: str, ind: int, lo: float | None, hi: float | None, nan_ok: bool, integer: bool) -> None:
        if integer:
            self.out(ind, f"if type({v}) is not int: return False")
        else:
            self.out(ind, f"if type({v}) is not float and type({v}) is not int: return False")
            finite = f"{v} - {v} != 0" + (f" and {v} == {v}" if nan_ok else "")
            self.out(ind, f"if {finite}: return False")
        if lo is not None:
            self.out(ind, f"if {v} < {_literal(lo)}: return False")
        if hi is not None:
            self.out(ind, f"if {v} > {_literal(hi)}: return False")

    def node(self, spec: Node, v: str, ind: int) -> None:
        if isinstance(spec, Int):
            self.num(v, ind, spec.lo, spec.hi, False, True)
        elif isinstance(spec, Float):
            self.num(v, ind, spec.lo, spec.hi, spec.nan_ok, False)
        elif isinstance(spec, Str):
            self.out(ind, f"if type({v}) is not str or len({v}) > {spec.max_len}: return False")
        elif isinstance(spec, Bool):
            self.out(ind, f"if type({v}) is not bool: return False")
        elif isinstance(spec, Bytes):
            self.out(ind, f"if not isinstance({v}, _BYTES) or len({v}) > {spec.max_len}: return False")
        elif isinstance(spec, Enum):
            self.out(
                ind,
                f"if type({v}) is not str or {v} not in {self.const(frozenset(spec.values))}: return False",
            )
        elif isinstance(spec, Vec):
            self.out(ind, f"if type({v}) is not list or len({v}) != {spec.n}: return False")
            x = self.var("x")
            self.out(ind, f"for {x} in {v}:")
            self.num(x, ind + 1, None, None, spec.nan_ok, False)
        elif isinstance(spec, List):
            self.out(
                ind,
                f"if type({v}) is not list or not {spec.min_len} <= len({v}) <= {spec.max_len}: return False",
            )
            x = self.var("x")
            self.out(ind, f"for {x} in {v}:")
            self.node(spec.item, x, ind + 1)
        elif isinstance(spec, Dict):
            self.out(ind, f"if type({v}) is not dict or len({v}) > {spec.max_len}: return False")
            k, x = self.var("k"), self.var("x")
            self.out(ind, f"for {k}, {x} in {v}.items():")
            self.out(ind + 1, f"if type({k}) is not str: return False")
            self.node(spec.value, x, ind + 1)
        elif isinstance(spec, Obj):
            self.out(ind, f"if type({v}) is not dict: return False")
            for name, sub in spec.required.items():
                x = self.var("f")
                self.out(ind, f"{x} = {v}.get({name!r}, _MISSING)")
                self.out(ind, f"if {x} is _MISSING: return False")
                self.node(sub, x, ind)
            for name, sub in spec.optional.items():
                x = self.var("f")
                self.out(ind, f"{x} = {v}.get({name!r})")
                self.out(ind, f"if {x} is not None:")
                self.node(sub, x, ind + 1)
                self.lines.append("    " * (ind + 1) + "pass")
        else:  # pragma: no cover - every node type is handled above
            raise TypeError(f"no fast path for {type(spec).__name__}")


def _literal(x: float) -> str:
    """A number as source text (``float('inf')`` has no literal)."""
    if isinstance(x, float) and not math.isfinite(x):
        return f"float({str(x)!r})"
    return repr(x)


def _function_name(message: str) -> str:
    """``valid_Detections_1`` for ``tagvio.Detections/1``."""
    return "valid_" + message.removeprefix("tagvio.").replace("/", "_").replace(".", "_")


def fast_source() -> str:
    """The source of tagvio/schema_fast.pyx.

    One predicate ``f(value) -> bool`` per message, True exactly when
    ``MESSAGES[name].check(value)`` passes; ``FAST`` naming them; ``SOURCE_SHA256`` of the
    text before it (what :func:`_compiled_fast` compares).
    """
    body = _fast_body()
    return body + f'SOURCE_SHA256 = "{hashlib.sha256(body.encode()).hexdigest()}"\n'


def _fast_body() -> str:
    consts: dict[str, str] = {}
    bodies = []
    for name, spec in MESSAGES.items():
        em = _Emitter(consts)
        em.node(spec, "v", 1)
        bodies.append(f"def {_function_name(name)}(v):\n" + "\n".join(em.lines) + "\n    return True\n")
    head = [
        "# cython: language_level=3",
        '"""Validity predicates of the wire messages, generated by tagvio.schema.fast_source: do not',
        "edit; after a change to tagvio/schema.py run ``python -m tagvio.schema schemas/`` (and",
        '``make venv`` compiles it again). tagvio/schema.py says why they are compiled."""',
        "",
        "_MISSING = object()",
        "_BYTES = (bytes, bytearray, memoryview)",
        *(f"{k} = {v}" for k, v in consts.items()),
    ]
    table = ["FAST = {", *(f"    {name!r}: {_function_name(name)}," for name in MESSAGES), "}"]
    return "\n".join(head) + "\n\n\n" + "\n\n".join(bodies) + "\n\n" + "\n".join(table) + "\n"


FAST_SOURCE = Path(__file__).with_name("schema_fast.pyx")
"""Where fast_source is written (and compiled from)."""


def _compiled_fast() -> dict[str, Any]:
    """The compiled predicates, if they were built from these specs; ImportError if not.

    A compiled module older than the specs would accept what the specs now refuse (or the
    reverse), so it is refused at import with the two commands that rebuild it.
    """
    from tagvio import schema_fast

    want = hashlib.sha256(_fast_body().encode()).hexdigest()
    if getattr(schema_fast, "SOURCE_SHA256", None) != want:
        raise ImportError(
            "tagvio/schema_fast is not built from tagvio/schema.py's specs: run "
            "`python -m tagvio.schema schemas/`, then `make venv` (pip compiles it again)"
        )
    return dict(schema_fast.FAST)


# --- the messages -----------------------------------------------------------------------

HEADER: dict[str, Node] = {
    "schema": Str(64, doc="message type and version, e.g. tagvio.Detections/1"),
    "stamp_ns": Int(0, doc="capture time of the source image, ns since the UNIX epoch (camera host clock)"),
    "seq": Int(0, doc="per-publisher sequence number"),
    "source": Str(128, doc="publishing service instance"),
}

POSE = Obj(
    {
        "p": Vec(3, doc="position, m"),
        "q": Vec(4, doc="rotation [w, x, y, z]"),
    }
)

TAG_POSE = Obj(
    {
        "p": Vec(3, doc="tag centre in the camera frame (T_CA translation), m"),
        "q": Vec(4, doc="T_CA rotation [w, x, y, z]"),
        "reproj_err_px": Float(0.0, doc="RMS corner reprojection error of this solution, px"),
    }
)

DETECTED_TAG = Obj(
    {
        "id": Int(0),
        "hamming": Int(0, 64),
        "decision_margin": Float(),
        "center_px": Vec(2, doc="raw (distorted) image centre, px"),
        "corners_px": List(Vec(2), 4, 4, doc="raw corners, px, the C library's det->p order"),
        "corners_undist_px": List(Vec(2), 4, 4, doc="undistorted corners in the same K, px"),
    },
    {
        "size_m": Float(0.0, doc="tag size from the map (black border edge), m"),
        "family": Str(64),
        "poses": List(TAG_POSE, 2, doc="T_CA solutions of the planar ambiguity, best first"),
        "ambiguity_ratio": Float(0.0, doc="err_best / err_alt: near 1 = ambiguous, near 0 = clear"),
    },
)

CANDIDATE = Obj(
    {
        "id": Int(0),
        "p": Vec(3, doc="candidate body position T_WB from this tag alone, m"),
        "q": Vec(4, doc="candidate body rotation [w, x, y, z]"),
        "inlier": Bool(),
        "reason": Str(128, doc="why it was rejected (empty for an inlier)"),
    },
    {"size_m": Float(0.0), "weight": Float(0.0)},
)

LATENCY = Obj({"p50": Float(0.0), "p99": Float(0.0)}, {"max": Float(0.0), "n": Int(0)})

MESSAGES: dict[str, Obj] = {
    "tagvio.Frame/1": Obj(
        {
            **HEADER,
            "camera": Str(64),
            "width": Int(1, 16384),
            "height": Int(1, 16384),
            "encoding": Enum(("mono8", "bgr8", "jpeg")),
            "data": Bytes(doc="row-major pixels (mono8/bgr8) or a JPEG file"),
        },
        {"exposure_s": Float(0.0), "frame_id": Str(64)},
        doc="A camera image. stamp_ns = mid-exposure capture time.",
    ),
    "tagvio.CameraInfo/1": Obj(
        {
            **HEADER,
            "camera": Str(64),
            "width": Int(1, 16384),
            "height": Int(1, 16384),
            "K": Vec(9, doc="row-major 3x3 intrinsics"),
            "distortion_model": Enum(("plumb_bob", "equidistant")),
            "D": List(Float(), 14, doc="distortion coefficients"),
        },
        {"T_BC": List(Float(), 16, 16, doc="row-major camera pose in the body frame")},
        doc="Camera calibration (latched: also served as a queryable).",
    ),
    "tagvio.Detections/1": Obj(
        {
            **HEADER,
            "camera": Str(64),
            "family": Str(64),
            "tags": List(DETECTED_TAG, 2000),
            "detector_ms": Float(0.0, doc="detection + pose time for this frame, ms"),
        },
        {
            "frame_seq": Int(0),
            "width": Int(1),
            "height": Int(1),
            "unknown_ids": List(Int(0), 2000, doc="decoded ids not in the map (dropped)"),
        },
        doc="All tags found in one frame, stamped with the frame's capture time.",
    ),
    "tagvio.VisionPose/1": Obj(
        {
            **HEADER,
            "estimator": Str(64, doc="method name, e.g. iqr+fir or multitag"),
            "valid": Bool(doc="false: no pose for this frame (the fields below are zeros)"),
            "p": Vec(3, doc="T_WB position: body origin in the map frame, m"),
            "q": Vec(4, doc="T_WB rotation [w, x, y, z]: body FRD to map"),
            "cov": Vec(
                36,
                doc="row-major 6x6 covariance of (x, y, z, rx, ry, rz); rotation small angles about map axes",
            ),
            "quality": Int(-1, 100, doc="1..100, -1 failed, 0 unknown (MAVLink ODOMETRY.quality)"),
            "n_used": Int(0),
            "n_tags": Int(0),
            "reset_counter": Int(0, 255),
            "compute_ms": Float(0.0),
            "candidates": List(CANDIDATE, 2000),
        },
        {"v": Vec(3, nan_ok=True, doc="velocity in the map frame, m/s")},
        doc="The fused visual-odometry pose of one frame.",
    ),
    "tagvio.Odometry/1": Obj(
        {
            **HEADER,
            "frame": Enum(("local_frd", "ned")),
            "p": Vec(3),
            "q": Vec(4),
            "v": Vec(3, nan_ok=True),
            "time_usec": Int(0, doc="autopilot clock of the estimate, us"),
        },
        {"pose_var": Vec(6, nan_ok=True, doc="variances x, y, z, roll, pitch, yaw")},
        doc="The autopilot's fused estimate (EKF).",
    ),
    "tagvio.Setpoint/1": Obj(
        {
            **HEADER,
            "p": Vec(3, doc="position reference, map frame, m"),
            "v": Vec(3, doc="velocity feed-forward, m/s"),
            "a": Vec(3, doc="acceleration feed-forward, m/s^2"),
            "yaw": Float(doc="rad"),
            "yaw_rate": Float(doc="rad/s"),
        },
        {
            "phase": Str(32, doc="takeoff | motion | rest | land | done"),
            "arm": Bool(doc="request arming + offboard (px4bridge acts only when enabled)"),
        },
        doc="A trajectory reference from the offboard service.",
    ),
    "tagvio.Truth/1": Obj(
        {
            **HEADER,
            "p": Vec(3, doc="body position in the map frame, m"),
            "q": Vec(4, doc="body attitude [w, x, y, z] (FRD to map)"),
            "v": Vec(3, doc="velocity in the map frame, m/s"),
            "w": Vec(3, doc="body angular rate (FRD), rad/s"),
        },
        {"armed": Bool(), "t_sim_ns": Int(0)},
        doc="Simulator ground truth (sim only).",
    ),
    "tagvio.Health/1": Obj(
        {
            **HEADER,
            "service": Str(64),
            "state": Enum(("starting", "ok", "degraded", "failed", "stopped")),
            "uptime_s": Float(0.0),
            "rates_hz": Dict(Float(0.0)),
            "latency_ms": Dict(LATENCY),
            "counters": Dict(Int(0)),
        },
        {"message": Str(512)},
        doc="Once per second from every service.",
    ),
}


# run as ``python -m tagvio.schema`` this module writes the source, so it must not need it built
FAST: dict[str, Any] = _compiled_fast() if __name__ != "__main__" else {}
"""The compiled validity predicates, one per message (see "the fast path")."""


def schema_family(schema: str) -> str:
    """``tagvio.Frame`` of ``tagvio.Frame/1``."""
    return schema.split("/", 1)[0]


def json_schema(name: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one message."""
    body = MESSAGES[name].json()
    body["properties"]["schema"] = {"const": name}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"https://tagvio.dev/schemas/{schema_family(name)}.json",
        "title": name,
        **body,
    }


def write_schemas(out_dir: Path) -> list[Path]:
    """Write one ``<Type>.json`` per message into ``out_dir``, and the fast path's source."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in MESSAGES:
        path = out_dir / f"{schema_family(name).removeprefix('tagvio.')}.json"
        path.write_text(json.dumps(json_schema(name), indent=2) + "\n")
        written.append(path)
    FAST_SOURCE.write_text(fast_source())
    written.append(FAST_SOURCE)
    return written


if __name__ == "__main__":
    for p in write_schemas(Path(sys.argv[1] if len(sys.argv) > 1 else "schemas")):
        print(p)
