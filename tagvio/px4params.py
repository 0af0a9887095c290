"""PX4 parameter files in QGroundControl's ``.params`` format: read, write, compare.

QGC writes (and PX4's own tools read) one parameter per line, tab-separated::

    # comment lines start with '#'
    1	1	EKF2_EV_CTRL	11	6
    1	1	EKF2_EVP_NOISE	0.020000000000000000	9

columns: vehicle id, component id, name, value, MAV_PARAM_TYPE (6 INT32, 9 REAL32; 1-5 and 7
other integer types are read as integers). Pure: the MAVLink transfer lives in
apps/px4params_cli.py, PX4 SITL start-up uses :func:`sitl_env` (PX4's rcS applies
``PX4_PARAM_<NAME>`` environment variables before any module starts, so EKF2 boots with them).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

from tagvio.errors import ConfigError

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
_INT_TYPES = {1, 2, 3, 4, 5, 6, 7, 8}
_FLOAT_REL_TOL = 1e-6  # PARAM_VALUE carries float32: compare reals to float32 precision


@dataclass(frozen=True)
class Param:
    """One parameter: its name (<= 16 chars), value and MAV_PARAM_TYPE."""

    name: str
    value: float
    type: int

    @property
    def is_int(self) -> bool:
        """True for the integer types (sent bytewise by PX4)."""
        return self.type in _INT_TYPES

    def text(self) -> str:
        """The value as PX4's shell and QGC write it."""
        return str(int(self.value)) if self.is_int else repr(float(self.value))


def load_params(path: str | Path) -> list[Param]:
    """Read a QGC .params file; ConfigError naming the file and line on bad input."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read PX4 parameter file ({err})") from err
    out: list[Param] = []
    seen: set[str] = set()
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        if len(cols) != 5:
            raise ConfigError(f"{p}:{no}: expected 5 columns (sysid compid NAME VALUE TYPE), got {len(cols)}")
        name = cols[2]
        if len(name) > 16 or not name.replace("_", "").isalnum():
            raise ConfigError(f"{p}:{no}: bad parameter name {name!r}")
        if name in seen:
            raise ConfigError(f"{p}:{no}: {name} given twice")
        try:
            ptype = int(cols[4])
            value = float(cols[3])
        except ValueError as err:
            raise ConfigError(f"{p}:{no}: bad value or type ({err})") from err
        if ptype not in _INT_TYPES and ptype not in (MAV_PARAM_TYPE_REAL32, 10):
            raise ConfigError(f"{p}:{no}: unknown MAV_PARAM_TYPE {ptype}")
        if not math.isfinite(value) or (ptype in _INT_TYPES and value != int(value)):
            raise ConfigError(f"{p}:{no}: {name} = {cols[3]} is not a valid value of type {ptype}")
        seen.add(name)
        out.append(Param(name, value, ptype))
    if not out:
        raise ConfigError(f"{p}: no parameters in the file")
    return out


def dump_params(params: list[Param], header: str = "") -> str:
    """The QGC .params text of ``params`` (``header`` lines become comments)."""
    lines = [f"# {h}".rstrip() for h in header.splitlines()]
    lines.append("# Vehicle-Id Component-Id Name Value Type")
    lines += [f"1\t1\t{p.name}\t{p.text()}\t{p.type}" for p in params]
    return "\n".join(lines) + "\n"


def same_value(a: Param, value: float) -> bool:
    """True when ``value`` (as read back) equals ``a`` to the precision of its type."""
    if a.is_int:
        return int(value) == int(a.value)
    return math.isclose(float(value), a.value, rel_tol=_FLOAT_REL_TOL, abs_tol=1e-9)


def diff(wanted: list[Param], actual: dict[str, float | None]) -> list[tuple[str, str, str]]:
    """(name, wanted, actual) of every parameter whose read-back differs or is missing."""
    out = []
    for p in wanted:
        got = actual.get(p.name)
        if got is None:
            out.append((p.name, p.text(), "missing"))
        elif not same_value(p, got):
            shown = str(int(got)) if p.is_int else f"{got:g}"
            out.append((p.name, p.text(), shown))
    return out


def sitl_env(params: list[Param]) -> dict[str, str]:
    """``PX4_PARAM_<NAME>=value`` for PX4 SITL's rcS (applied before EKF2 starts)."""
    return {f"PX4_PARAM_{p.name}": p.text() for p in params}


def to_wire(p: Param) -> float:
    """The float PARAM_SET / PARAM_VALUE carries: integers bytewise (PX4's encoding), reals as is."""
    if p.is_int:
        return float(struct.unpack("<f", struct.pack("<i", int(p.value)))[0])
    return float(p.value)


def from_wire(raw: float, ptype: int) -> float:
    """A PARAM_VALUE's value: integer types decoded bytewise (PX4), REAL32 as is."""
    if ptype in _INT_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def param_name(raw: object) -> str:
    """A PARAM_* message's param_id as text (pymavlink gives str or bytes, NUL-padded)."""
    text = raw.decode("ascii", errors="replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0]
