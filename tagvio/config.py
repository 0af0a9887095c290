"""One loader for service configs: YAML file + environment + overrides -> a frozen dataclass.

Each service declares its config as a frozen dataclass with typed, defaulted fields. The
loader accepts the seed's ROS 2 parameter files as they are (the ``ros__parameters``
mapping is used) and the seed's parameter names through an alias table, checks every
value against the field's type, and names the file and key of anything wrong.

Precedence (lowest first): dataclass defaults, the YAML file, ``TAGVIO_<SERVICE>_<FIELD>``
environment variables (YAML scalars), explicit overrides (``--set key=value``).
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from tagvio.errors import ConfigError
from tagvio.tagmap import find_ros_parameters

T = TypeVar("T")

__all__ = ["coerce", "load_config", "parse_overrides", "read_yaml"]


def read_yaml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """A YAML mapping from a file (its ``ros__parameters`` if it is a ROS 2 parameter file).

    ``what`` names the kind of file in errors ("scenario", "stack file", ...).
    """
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as err:
        raise ConfigError(f"{p}: cannot read {what}: {err.strerror}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{p}: not valid YAML: {err}") from err
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{p}: a {what} must be a YAML mapping")
    ros = find_ros_parameters(doc)
    return dict(ros) if ros is not None else doc


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["a=1", "b=[1, 2]"]`` -> ``{"a": 1, "b": [1, 2]}`` (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key=value")
        out[key.strip()] = yaml.safe_load(value)
    return out


def coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (int -> float, list -> tuple)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: expected one of {list(args)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{where}: unexpected {value!r}")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(
                coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        item = args[0] if args else Any
        seq = [coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return _build(tp, value, where)
    raise ConfigError(f"{where}: unsupported config type {tp!r}")


def _build(cls: type[T], values: Mapping[str, Any], where: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs = {k: coerce(v, hints[k], f"{where}: {k}") for k, v in values.items()}
    try:
        return cls(**kwargs)
    except ConfigError as err:  # a __post_init__ check: name the file too
        if where in str(err):
            raise
        raise ConfigError(f"{where}: {err}") from err
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err


def load_config(
    cls: type[T],
    path: str | Path | None = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    env_prefix: str | None = None,
    env: Mapping[str, str] | None = None,
    translate: Callable[[dict[str, Any], str], dict[str, Any]] | None = None,
    ignore: frozenset[str] = frozenset(),
) -> T:
    """Build a frozen config dataclass from defaults, a file, env and overrides.

    Args:
        cls: the config dataclass.
        path: YAML file (native, or a seed ROS 2 parameter file).
        overrides: highest-precedence values (CLI ``--set``).
        env_prefix: e.g. ``TAGVIO_DETECTOR_``; ``<prefix><FIELD>`` (upper case) overrides a field.
        env: the environment to read (default os.environ).
        translate: maps the seed's names to this config's (``(values, source) -> values``).
        ignore: keys to drop silently (seed parameters that have no meaning here).

    Raises:
        ConfigError: naming the file and key of an unknown key or a badly typed value.
    """
    values: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        values.update(read_yaml(path))
    if translate is not None:
        values = translate(values, source)
    values = {k: v for k, v in values.items() if k not in ignore}
    if env_prefix:
        e = os.environ if env is None else env
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        for name in names:
            raw = e.get(env_prefix + name.upper())
            if raw is not None:
                try:
                    values[name] = yaml.safe_load(raw)
                except yaml.YAMLError as err:
                    raise ConfigError(f"{env_prefix}{name.upper()}: not a YAML value: {err}") from err
    if overrides:
        values.update(overrides)
    return _build(cls, values, source)
