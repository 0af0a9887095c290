"""Estimator methods, one file each.

A module defines either

- ``FILTER``: a thesis outlier filter class (``Filter(params)`` with ``name`` and
  ``apply(cands, ctx)``), chained with ``+`` in a spec (``two-size+iqr``), or
- ``ESTIMATOR``: a complete estimator class (``cls(tag_map, T_BC, camera, params)``).

``NAME`` is the spec name. Adding a method = adding one file here.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

_REGISTRY: dict[str, tuple[str, Any]] | None = None


def registry() -> dict[str, tuple[str, Any]]:
    """``{name: ("filter" | "estimator", class)}`` of every module in this package."""
    global _REGISTRY
    if _REGISTRY is None:
        reg: dict[str, tuple[str, Any]] = {}
        for info in pkgutil.iter_modules(__path__):
            if info.name.startswith("_"):
                continue
            mod = importlib.import_module(f"{__name__}.{info.name}")
            name = getattr(mod, "NAME", None)
            if name is None:
                continue
            if hasattr(mod, "FILTER"):
                reg[name] = ("filter", mod.FILTER)
            elif hasattr(mod, "ESTIMATOR"):
                reg[name] = ("estimator", mod.ESTIMATOR)
        _REGISTRY = reg
    return _REGISTRY
