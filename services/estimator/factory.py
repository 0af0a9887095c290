"""``make_estimator(spec, tag_map, T_BC, camera=None)``: a spec name -> a ready estimator.

Specs: ``multitag``; thesis chains of filters joined by ``+`` (``jbo``, ``two-size``,
``iqr``, ``euc``, ``mean``; e.g. ``two-size+iqr``); any of them with a trailing ``+fir``.
Or a mapping ``{method: "iqr+fir", params: {...}}`` (params: see config.Params).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from services.estimator.config import Params, make_params
from services.estimator.core import Estimator
from services.estimator.fir import FirStage
from services.estimator.methods import registry
from services.estimator.thesis import ThesisEstimator
from tagvio.camera_model import CameraModel
from tagvio.errors import ConfigError
from tagvio.tagmap import TagMap


def method_names() -> list[str]:
    """Every method name (filters and full estimators) plus the ``fir`` stage."""
    return sorted([*registry(), "fir"])


def make_estimator(
    spec: str | dict[str, Any],
    tag_map: TagMap,
    T_BC: ArrayLike | None = None,
    camera: CameraModel | None = None,
    params: Params | dict[str, Any] | None = None,
) -> Estimator:
    """Build the estimator a spec names.

    Args:
        spec: ``"iqr+fir"``, ``"multitag"``, ... or ``{"method": ..., "params": {...}}``.
        tag_map: the map.
        T_BC: camera pose in the body frame (None: identity, the body is the camera).
        camera: camera model (multitag needs its K; may be set later with set_camera).
        params: Params or a mapping of parameter overrides (merged under spec params).

    Raises:
        ConfigError: unknown method, bad combination or bad parameter.
    """
    merged: dict[str, Any] = {}
    if isinstance(params, Params):
        import dataclasses

        merged.update(dataclasses.asdict(params))
    elif params:
        merged.update(params)
    if isinstance(spec, dict):
        method = spec.get("method")
        if not isinstance(method, str):
            raise ConfigError(f"estimator spec {spec!r}: needs a 'method' name")
        merged.update(spec.get("params") or {})
    else:
        method = spec
    prm = make_params(merged, f"estimator {method}")
    T = np.eye(4) if T_BC is None else np.asarray(T_BC, dtype=np.float64)
    parts = [s.strip() for s in method.split("+") if s.strip()]
    if not parts:
        raise ConfigError("empty estimator spec")
    fir = parts[-1] == "fir"
    if fir:
        parts = parts[:-1]
    if "fir" in parts or not parts:
        raise ConfigError(f"estimator {method!r}: 'fir' may only come last, after a method")
    reg = registry()
    unknown = [s for s in parts if s not in reg]
    if unknown:
        raise ConfigError(f"estimator {method!r}: unknown method(s) {unknown}; known: {method_names()}")
    kinds = {reg[s][0] for s in parts}
    est: Estimator
    if "estimator" in kinds:
        if len(parts) != 1:
            raise ConfigError(f"estimator {method!r}: {parts[0]} cannot be chained with other methods")
        est = reg[parts[0]][1](tag_map, T, camera, prm)
    else:
        est = ThesisEstimator("+".join(parts), [reg[s][1](prm) for s in parts], tag_map, T, prm)
    if fir:
        est = FirStage(est, prm.fir_weight, prm.fir_reset_gap_s)
    return est
