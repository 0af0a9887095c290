"""Zenoh key expressions of tagvio (schemas/KEYS.md lists them with their payloads).

``<v>`` is the vehicle namespace (default ``uav0``), ``<c>`` a camera name. One function
per key so that a typo is an AttributeError, not a silent new topic.
"""

from __future__ import annotations

import re

DEFAULT_VEHICLE = "uav0"
DEFAULT_CAMERA = "down"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def _check(name: str, what: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_' or '-' (no '/', '*', '$')")
    return name


def root(v: str = DEFAULT_VEHICLE) -> str:
    """Every key of one vehicle starts here."""
    return f"tagvio/{_check(v, 'vehicle')}"


def image(v: str = DEFAULT_VEHICLE, c: str = DEFAULT_CAMERA) -> str:
    """Frame messages of camera ``c``."""
    return f"{root(v)}/camera/{_check(c, 'camera')}/image"


def camera_info(v: str = DEFAULT_VEHICLE, c: str = DEFAULT_CAMERA) -> str:
    """CameraInfo of camera ``c`` (published and served as a queryable)."""
    return f"{root(v)}/camera/{_check(c, 'camera')}/info"


def detections(v: str = DEFAULT_VEHICLE) -> str:
    """Detections of the vehicle's detector."""
    return f"{root(v)}/detections"


def vo(v: str = DEFAULT_VEHICLE, name: str = "main") -> str:
    """VisionPose of the estimator instance ``name``."""
    return f"{root(v)}/vo/{_check(name, 'estimator name')}"


def ekf_odometry(v: str = DEFAULT_VEHICLE) -> str:
    """Odometry of the autopilot's EKF."""
    return f"{root(v)}/ekf/odometry"


def setpoint(v: str = DEFAULT_VEHICLE) -> str:
    """Setpoint from the offboard service."""
    return f"{root(v)}/setpoint"


def truth(v: str = DEFAULT_VEHICLE) -> str:
    """Truth from the simulator."""
    return f"{root(v)}/sim/truth"


def health(v: str = DEFAULT_VEHICLE, service: str = "*") -> str:
    """Health of one service (or ``*`` for all of them)."""
    return f"{root(v)}/health/{service if service == '*' else _check(service, 'service')}"


def map_key(v: str = DEFAULT_VEHICLE) -> str:
    """The tag map, served as a queryable (native YAML text in a msgpack-free payload)."""
    return f"{root(v)}/map"


def all_keys(v: str = DEFAULT_VEHICLE) -> str:
    """Selector matching every key of a vehicle (recorder default)."""
    return f"{root(v)}/**"
