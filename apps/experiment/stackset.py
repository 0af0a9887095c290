"""A scenario as the settings of a live stack: one function for ``tagvio demo`` and live experiments.

:func:`scenario_sets` turns a scenario (DESIGN.md section 5) into ``--set key=value`` values
per service, so the demo (configs/stack/sim.yaml plus these) and ``tagvio experiment --live``
(a stack built here) fly the same scenario the same way: vehicle, seed, launch spot and
heading, map, camera intrinsics (a camera_info file) and image effects, estimator,
trajectory and the scenario's per-service sections.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from pathlib import Path
from typing import Any

import yaml

from apps.experiment.scenario import Scenario, resolve_path
from tagvio.camera_model import save_camera

_INTRINSICS = frozenset({"width", "height", "fx", "fy", "cx", "cy", "dist", "model", "name"})


def _config_fields(service: str) -> set[str] | None:
    """Field names of ``services/<service>/config.py``'s Config (None when it cannot be read)."""
    try:
        mod = importlib.import_module(f"services.{service}.config")
        return {f.name for f in dataclasses.fields(mod.Config)}
    except (ImportError, AttributeError, TypeError):
        return None


def trajectory_file(scn: Scenario, out: Path) -> Path:
    """The scenario's trajectory as a file offboard reads (an inline one is written to ``out``)."""
    if isinstance(scn.trajectory, str):
        return resolve_path(scn.trajectory, scn.path).resolve()
    p = out / "trajectory.yaml"
    p.write_text(yaml.safe_dump({"offboard_control": {"ros__parameters": scn.trajectory}}, sort_keys=False))
    return p


def scenario_sets(scn: Scenario, out: Path) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Per-service config values that make a live stack fly ``scn``; and the keys dropped.

    Writes ``out/camera_info.yaml`` (and ``out/trajectory.yaml`` for an inline trajectory)
    and the vehicle file. Keys a service's Config does not have are left out and named
    ``service.key`` in the second value (the caller says so).
    """
    traj = scn.trajectory_params()
    start = scn.launch or (float(traj.StartingPoint[0]), float(traj.StartingPoint[1]))
    vehicle = scn.vehicle_file(out)
    cam_info = save_camera(scn.camera_model(), out / "camera_info.yaml", f"camera of scenario {scn.name}")
    m = str(scn.map_path.resolve())
    want: dict[str, dict[str, Any]] = {
        "sim": {
            "vehicle": vehicle,
            "seed": scn.seed,
            "start_position": [float(start[0]), float(start[1]), 0.0],
            "start_yaw_deg": math.degrees(traj.yaw),
            **scn.sim,
        },
        "camera": {
            # intrinsics travel in the camera_info file; the rest are image effects and the rate
            **{k: v for k, v in scn.camera.items() if k not in _INTRINSICS},
            "source": "sim",
            "camera_info": str(cam_info),
            "camera": str(scn.camera.get("name", "down")),
            "map": m,
            "vehicle": vehicle,
            "seed": scn.seed,
        },
        "detector": {"map": m, **scn.detector},
        "estimator": {"map": m, "estimator": scn.estimator, "name": "main", "vehicle_model": vehicle},
        "px4bridge": {"offboard": True, **scn.px4bridge},
        "offboard": {
            "trajectory": str(trajectory_file(scn, out)),
            "arm": True,
            "exit_when_done": True,
            "done_hold_s": 1.0,
        },
        "viz": {"map_path": m},
    }
    dropped: list[str] = []
    sets: dict[str, dict[str, Any]] = {}
    for svc, kv in want.items():
        fields = _config_fields(svc)
        sets[svc] = {k: v for k, v in kv.items() if fields is None or k in fields}
        dropped += [f"{svc}.{k}" for k in kv if k not in sets[svc]]
    return sets, dropped


def set_args(values: dict[str, Any]) -> list[str]:
    """``--set key=value`` arguments (values as YAML/JSON text, which the services parse)."""
    out: list[str] = []
    for k, v in values.items():
        text = v if isinstance(v, str) else json.dumps(list(v) if isinstance(v, tuple) else v)
        out += ["--set", f"{k}={text}"]
    return out
