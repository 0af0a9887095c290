"""Scenario files (DESIGN.md section 5): map, vehicle, camera, trajectory, estimator, seed.

```yaml
name: qr01-square                       # optional (default: the file's stem)
map: configs/maps/seed-737.yaml
vehicle: qr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0}
trajectory: configs/trajectories/square.yaml   # or an inline mapping of the seed keys
estimator: iqr+fir                      # a name, or {method: ..., params: {...}}
seed: 1
# optional tagvio sections:
detector: {quad_decimate: 2}            # services/detector Config overrides
sim: {physics_hz: 500}                  # services/sim Config overrides
px4bridge: {}                           # services/px4bridge Config overrides
lockstep: {camera_ms: 10, detector_ms: 4, estimator_ms: 1, transport_ms: 1}
vehicle_overrides: {dynamics: {ground_clearance_m: 0.2}}   # merged into the vehicle file
launch: [2.45, 1.675]                   # where the vehicle stands before take-off (default: below A)
faults: [{at_s: 9.0, kill: detector, restart_after_s: 0.5}]  # live runs only (faults.py)
estimator_map: wrong-map.yaml           # lockstep only: the map the detector and estimator are
                                        # given (default: map); the world is rendered from map
extra_tags:                             # lockstep only: drawn in the world, in no map the
  - {id: 149, position: [2.08, 1.72, -0.001]}  # detector or estimator gets (a second print of
                                        # 149 lying on the mat, 1 mm up); size and rotation
                                        # default to the map's tag of that id
```

``vehicle_overrides`` is deep-merged into the vehicle file (configs/vehicles/<name>.yaml);
the merged file is written into the output directory (``vehicle.yaml``) and used by every
part of the flight (simulator, estimator, live processes), so both modes fly the same
vehicle.

Relative paths are looked up from the current directory, then the scenario file's
directory, then the repository root. Camera keys besides the intrinsics are the renderer's
Effects (noise_sigma, shot_noise, exposure_s, motion_blur, vignetting, gain_jitter,
rolling_shutter_s).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from apps.experiment.faults import Fault, parse_faults
from tagvio.camera_model import CameraModel
from tagvio.config import load_config, read_yaml
from tagvio.errors import ConfigError
from tagvio.geometry import rot_to_quat
from tagvio.render import Effects
from tagvio.tagmap import Tag, TagMap, tag_from_entry
from tagvio.trajectory import TEST_NAMES, TrajectoryParams, load_trajectory

REPO = Path(__file__).resolve().parents[2]

_CAMERA_INTRINSICS = ("width", "height", "fx", "fy", "cx", "cy", "dist", "model", "rate_hz", "name")
_KNOWN = {
    "name",
    "map",
    "vehicle",
    "camera",
    "trajectory",
    "estimator",
    "seed",
    "detector",
    "sim",
    "px4bridge",
    "lockstep",
    "description",
    "vehicle_overrides",
    "launch",
    "faults",
    "estimator_map",
    "extra_tags",
}


@dataclass(frozen=True)
class LockstepTiming:
    """Modelled pipeline delays of a lockstep run (deterministic; ms).

    A frame stamped at t (mid-exposure) reaches the detector at t + camera_ms, its pose the
    bridge at t + camera_ms + detector_ms + estimator_ms + transport_ms. Defaults are the
    medians measured on the development machine (720x480, quad_decimate 2).
    """

    camera_ms: float = 10.0
    detector_ms: float = 4.0
    estimator_ms: float = 1.0
    transport_ms: float = 1.0
    step_ms: float = 4.0
    """base tick of the loop (MAVLink exchange, the autopilot stepped in these increments)."""

    @property
    def latency_ms(self) -> float:
        """Capture -> bridge."""
        return self.camera_ms + self.detector_ms + self.estimator_ms + self.transport_ms


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario; see the module docstring."""

    name: str
    path: Path | None
    map_path: Path
    vehicle: str
    camera: dict[str, Any]
    trajectory: str | dict[str, Any]
    estimator: str | dict[str, Any]
    seed: int
    detector: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] = field(default_factory=dict)
    px4bridge: dict[str, Any] = field(default_factory=dict)
    lockstep: LockstepTiming = field(default_factory=LockstepTiming)
    vehicle_overrides: dict[str, Any] = field(default_factory=dict)
    launch: tuple[float, float] | None = None
    faults: tuple[Fault, ...] = ()
    estimator_map: Path | None = None  # what the detector and estimator believe (default map_path)
    extra_tags: tuple[dict[str, Any], ...] = ()  # world-only tags (world_tags)

    def world_tags(self, tag_map: TagMap) -> list[Tag]:
        """The ``extra_tags`` as Tags (size and rotation default to ``tag_map``'s tag of that id).

        The world the renderer draws is the map plus these; the detector and estimator are
        never told about them (TagMap keeps one pose per id: a second print is not a map entry).
        """
        out = []
        where = f"{self.path}: extra_tags"
        for i, e in enumerate(self.extra_tags):
            base = tag_map.get(e["id"])
            entry = dict(e)
            if base is not None:
                entry.setdefault("size", base.size)
                entry.setdefault("rotation", rot_to_quat(base.T_WA[:3, :3]).tolist())
            if "size" not in entry:
                raise ConfigError(f"{where}[{i}]: id {e['id']} is not in the map: give its size")
            out.append(tag_from_entry(entry, i, where))
        return out

    @property
    def estimator_name(self) -> str:
        """The estimator's name in reports (``iqr+fir``, or a dict spec's method)."""
        if isinstance(self.estimator, dict):
            return str(self.estimator.get("name") or self.estimator.get("method"))
        return self.estimator

    @property
    def trajectory_name(self) -> str:
        """``square``, ``step``, ... (the file stem, or the inline test's name)."""
        if isinstance(self.trajectory, str):
            return Path(self.trajectory).stem
        return TEST_NAMES.get(int(self.trajectory.get("test", 0)), "inline")

    @property
    def rate_hz(self) -> float:
        """Camera frame rate."""
        return float(self.camera.get("rate_hz", 20.0))

    def info(self) -> dict[str, Any]:
        """The names metrics.json carries."""
        return {
            "scenario": self.name,
            "estimator": self.estimator_name,
            "vehicle": self.vehicle,
            "trajectory": self.trajectory_name,
            "seed": self.seed,
        }

    def vehicle_file(self, out_dir: Path) -> str:
        """The vehicle to fly: the preset/file name, or a merged copy written into ``out_dir``."""
        if not self.vehicle_overrides:
            return self.vehicle
        from tagvio.vehicle import resolve_vehicle_path

        base = yaml.safe_load(resolve_vehicle_path(self.vehicle).read_text()) or {}
        merged = _deep_merge(base, self.vehicle_overrides)
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / "vehicle.yaml"
        path.write_text(
            f"# {self.vehicle} with the scenario's vehicle_overrides {self.vehicle_overrides}\n"
            + yaml.safe_dump(merged, sort_keys=False)
        )
        return str(path.resolve())

    def with_(self, **changes: Any) -> Scenario:
        """A copy with some fields replaced (estimator, seed)."""
        return dataclasses.replace(self, **changes)

    def camera_model(self) -> CameraModel:
        """The camera model of the camera block."""
        c = self.camera
        return CameraModel.simple(
            int(c["width"]),
            int(c["height"]),
            float(c["fx"]),
            float(c.get("fy", c["fx"])),
            float(c.get("cx", c["width"] / 2.0)),
            float(c.get("cy", c["height"] / 2.0)),
            dist=c.get("dist", ()),
            model=c.get("model", "plumb_bob"),
            name=str(c.get("name", "down")),
        )

    def effects(self) -> Effects:
        """The renderer's Effects of the camera block."""
        names = {f.name for f in dataclasses.fields(Effects)}
        kw = {k: v for k, v in self.camera.items() if k not in _CAMERA_INTRINSICS}
        unknown = sorted(set(kw) - names)
        if unknown:
            raise ConfigError(f"{self.path}: camera: unknown key(s) {unknown}; effects are {sorted(names)}")
        return Effects(**kw)

    def trajectory_params(self) -> TrajectoryParams:
        """The trajectory entry's parameters (a file in the seed format, or inline keys)."""
        if isinstance(self.trajectory, str):
            return load_trajectory(resolve_path(self.trajectory, self.path))
        return load_config(TrajectoryParams, None, overrides=self.trajectory, ignore=frozenset({"debug"}))


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def resolve_path(p: str | Path, scenario_path: Path | None) -> Path:
    """A scenario's relative path: from cwd, the scenario's directory, or the repository root."""
    q = Path(p)
    if q.is_absolute() or q.exists():
        return q
    for base in ([scenario_path.parent] if scenario_path else []) + [REPO]:
        if (base / q).exists():
            return base / q
    raise ConfigError(f"{scenario_path}: file {p!r} not found (from cwd, the scenario's folder or {REPO})")


def load_scenario(path: str | Path) -> Scenario:
    """Parse a scenario file.

    Raises:
        ConfigError: naming the file and key of anything missing or wrong.
    """
    p = Path(path)
    return scenario_from_dict(read_yaml(p, "scenario"), p)


def scenario_from_dict(doc: dict[str, Any], path: Path | None = None) -> Scenario:
    """A Scenario from a parsed mapping (see load_scenario)."""
    where = str(path or "<scenario>")
    unknown = sorted(set(doc) - _KNOWN)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(_KNOWN)}")
    for key in ("map", "vehicle", "camera", "trajectory"):
        if key not in doc:
            raise ConfigError(f"{where}: missing key {key!r}")
    cam = doc["camera"]
    if not isinstance(cam, dict) or any(k not in cam for k in ("width", "height", "fx")):
        raise ConfigError(f"{where}: camera needs at least width, height and fx")
    traj = doc["trajectory"]
    if not isinstance(traj, str | dict):
        raise ConfigError(f"{where}: trajectory must be a file path or a mapping of seed keys")
    est = doc.get("estimator", "iqr+fir")
    if not isinstance(est, str | dict):
        raise ConfigError(f"{where}: estimator must be a name or {{method: ..., params: ...}}")
    seed = doc.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"{where}: seed must be an integer")
    lock = doc.get("lockstep") or {}
    try:
        timing = LockstepTiming(**lock)
    except TypeError as err:
        raise ConfigError(f"{where}: lockstep: {err}") from err
    for sec in ("detector", "sim", "px4bridge", "vehicle_overrides"):
        if not isinstance(doc.get(sec) or {}, dict):
            raise ConfigError(f"{where}: {sec} must be a mapping of config overrides")
    return Scenario(
        name=str(doc.get("name") or (path.stem if path else "scenario")),
        path=path,
        map_path=resolve_path(doc["map"], path),
        vehicle=str(doc["vehicle"]),
        camera=dict(cam),
        trajectory=traj if isinstance(traj, dict) else str(traj),
        estimator=est,
        seed=seed,
        detector=dict(doc.get("detector") or {}),
        sim=dict(doc.get("sim") or {}),
        px4bridge=dict(doc.get("px4bridge") or {}),
        lockstep=timing,
        vehicle_overrides=dict(doc.get("vehicle_overrides") or {}),
        launch=_launch(doc.get("launch"), where),
        faults=parse_faults(doc.get("faults"), where),
        estimator_map=resolve_path(doc["estimator_map"], path) if doc.get("estimator_map") else None,
        extra_tags=_extra_tags(doc.get("extra_tags"), where),
    )


def _extra_tags(v: Any, where: str) -> tuple[dict[str, Any], ...]:
    """``extra_tags`` checked for shape (each {id, position, [size], [rotation]}); Tags come later."""
    if v is None:
        return ()
    ok = isinstance(v, list) and all(
        isinstance(e, dict) and isinstance(e.get("id"), int) and "position" in e for e in v
    )
    if not ok:
        raise ConfigError(f"{where}: extra_tags must be a list of {{id, position, [size], [rotation]}}")
    return tuple(dict(e) for e in v)


def _launch(v: Any, where: str) -> tuple[float, float] | None:
    if v is None:
        return None
    if not isinstance(v, list | tuple) or len(v) != 2 or not all(isinstance(x, int | float) for x in v):
        raise ConfigError(f"{where}: launch must be [x, y] in metres")
    return float(v[0]), float(v[1])
