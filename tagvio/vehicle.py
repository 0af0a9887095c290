"""Vehicle files (configs/vehicles/*.yaml): mass, size and the camera extrinsics T_BC.

Other sections (``dynamics``, ``controller``, ...) belong to the simulator and are kept in
``sections`` for it to read; this module only fixes the parts everyone shares.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio.config import read_yaml
from tagvio.errors import ConfigError
from tagvio.geometry import invert, transform_cam_body_seed

VEHICLE_DIR = Path(__file__).resolve().parent.parent / "configs" / "vehicles"


@dataclass(frozen=True)
class Vehicle:
    """A vehicle: name, mass, size, camera pose in the body frame, and simulator sections."""

    name: str
    mass_kg: float
    size_m: float
    T_BC: NDArray[np.float64] = field(repr=False)
    camera_calibration: str | None = None
    sections: dict[str, Any] = field(default_factory=dict, repr=False)
    source: str = "<memory>"

    @property
    def T_CB(self) -> NDArray[np.float64]:
        """Body pose in the camera frame (the seed's offset_camera_body is its translation)."""
        return invert(self.T_BC)


def _num(doc: dict[str, Any], key: str, where: str) -> float:
    v = doc.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
        raise ConfigError(f"{where}: {key} must be a positive number, got {v!r}")
    return float(v)


def resolve_vehicle_path(name_or_path: str | Path) -> Path:
    """``qr01`` -> configs/vehicles/qr01.yaml; a path is returned as is."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    candidate = VEHICLE_DIR / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = ", ".join(sorted(f.stem for f in VEHICLE_DIR.glob("*.yaml")))
        raise ConfigError(f"unknown vehicle {name_or_path!r}; known: {known}, or give a file path")
    return candidate


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    """Load a vehicle by preset name or file path."""
    path = resolve_vehicle_path(name_or_path)
    doc = read_yaml(path)
    where = str(path)
    cam = doc.get("camera", {})
    if not isinstance(cam, dict):
        raise ConfigError(f"{where}: camera must be a mapping")
    try:
        angles = [float(cam.get(k, 0)) for k in ("roll_cam", "pitch_cam", "yaw_cam")]
        offset = [float(v) for v in cam.get("offset_camera_body", [0.0, 0.0, 0.0])]
        if len(offset) != 3:
            raise ValueError("offset_camera_body needs 3 numbers")
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: camera: {err}") from err
    T_CB = transform_cam_body_seed(angles[0], angles[1], angles[2], offset)
    known = {"name", "mass_kg", "size_m", "camera"}
    return Vehicle(
        name=str(doc.get("name", path.stem)),
        mass_kg=_num(doc, "mass_kg", where),
        size_m=_num(doc, "size_m", where),
        T_BC=invert(T_CB),
        camera_calibration=cam.get("calibration"),
        sections={k: v for k, v in doc.items() if k not in known},
        source=where,
    )
