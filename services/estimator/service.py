"""``tagvio run estimator``: Detections in, VisionPose out, over Zenoh (a thin adapter).

Subscribes ``tagvio/<v>/detections`` (Detections/1), ``tagvio/<v>/ekf/odometry``
(Odometry/1, for ``euc``) and ``tagvio/<v>/camera/<c>/info`` (CameraInfo/1, the K multitag
needs unless ``camera`` is a file); publishes ``tagvio/<v>/vo/<name>`` (VisionPose/1) and
Health. See README.md.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.estimator.config import SEED_IGNORED, Config, translate_seed
from services.estimator.factory import make_estimator
from tagvio import keys
from tagvio.bus import Bus
from tagvio.camera_model import CameraModel, load_camera
from tagvio.config import load_config, parse_overrides
from tagvio.errors import ConfigError, TagvioError, WireError
from tagvio.geometry import invert, transform_cam_body_seed
from tagvio.service import ServiceDef, service_main
from tagvio.tagmap import load_map

log = logging.getLogger("tagvio.estimator")
REPO = Path(__file__).resolve().parents[2]


def resolve_T_BC(cfg: Config) -> np.ndarray | None:
    """T_BC from the seed extrinsics in the config, else ``vehicle_model``, else None (body = camera)."""
    if any(v is not None for v in (cfg.roll_cam, cfg.pitch_cam, cfg.yaw_cam, cfg.offset_camera_body)):
        T_CB = transform_cam_body_seed(
            cfg.roll_cam or 0.0,
            cfg.pitch_cam or 0.0,
            cfg.yaw_cam or 0.0,
            cfg.offset_camera_body or (0.0, 0.0, 0.0),
        )
        return invert(T_CB)
    if not cfg.vehicle_model:
        return None
    name = cfg.vehicle_model
    from tagvio.vehicle import load_vehicle

    return load_vehicle(name).T_BC


def load(path: str | None, overrides: dict[str, Any]) -> Config:
    """The service config (native YAML or a seed apriltag_virtual_map.yaml)."""
    return load_config(
        Config,
        path,
        overrides=overrides,
        env_prefix="TAGVIO_ESTIMATOR_",
        translate=translate_seed,
        ignore=SEED_IGNORED,
    )


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tagvio run estimator", description="pose estimator service")
    ap.add_argument("--config", help="config YAML (native, or a seed apriltag_virtual_map.yaml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="vehicle namespace (default uav0)")
    ap.add_argument("--instance", help="service instance name (Health key), default estimator-<name>")
    ap.add_argument("--map", help="tag map file (same as --set map=FILE)")
    ap.add_argument("--estimator", help="method spec (same as --set estimator=SPEC)")
    ap.add_argument("--name", help="output name, vo/<name> (same as --set name=NAME)")
    return ap


@dataclass(frozen=True)
class Setup:
    """The estimator made from its config before the session opens (map, extrinsics, method)."""

    cfg: Config
    est: Any
    camera: CameraModel | None


def setup(a: argparse.Namespace) -> Setup:
    """Config, map, T_BC and the estimator; ConfigError on anything wrong."""
    overrides = parse_overrides(a.set)
    for k in ("map", "estimator", "name"):
        if getattr(a, k):
            overrides[k] = getattr(a, k)
    cfg = load(a.config, overrides)
    if not cfg.map:
        raise ConfigError("estimator: no map (set map=FILE or --map)")
    tag_map = load_map(cfg.map)
    camera = load_camera(cfg.camera) if cfg.camera else None
    est = make_estimator({"method": cfg.estimator, "params": cfg.params}, tag_map, resolve_T_BC(cfg), camera)
    return Setup(cfg, est, camera)


class EstimatorService:
    """Decoded messages in, VisionPose out; owns the estimator and the EKF/camera state.

    Detections wait in an inbox of 4 (a slow estimator skips the OLDEST frame, never queues
    latency); ``run`` estimates them one by one and publishes ``vo/<name>``.
    """

    def __init__(self, cfg: Config, est: Any, bus: Bus) -> None:
        self.cfg = cfg
        self.est = est
        self.bus = bus
        self.ekf: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self.inbox: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=4)
        self.pub: Any = None

    def declare(self, camera: CameraModel | None) -> None:
        """Subscribe, declare the VisionPose publisher, ask for the CameraInfo.

        The service does this; the handlers (``handle``, ``on_ekf``, ...) work without it.
        """
        cfg, bus, vehicle = self.cfg, self.bus, self.bus.vehicle
        info_key = keys.camera_info(vehicle, cfg.camera_name)
        bus.subscribe(info_key, self.on_camera_info, expect="tagvio.CameraInfo/1")
        bus.subscribe(keys.ekf_odometry(vehicle), self.on_ekf, expect="tagvio.Odometry/1")
        bus.subscribe(keys.detections(vehicle), self.on_detections, expect="tagvio.Detections/1")
        self.pub = bus.publisher(keys.vo(vehicle, cfg.name))
        if camera is None and hasattr(getattr(self.est, "inner", self.est), "set_camera"):
            first = bus.get(info_key, expect="tagvio.CameraInfo/1", timeout=1.0)
            if first is not None:
                self.on_camera_info(first, info_key)
        bus.stats.set_state("ok")
        log.info(
            "estimator %s (%s) on %s -> %s",
            cfg.name,
            self.est.name,
            keys.detections(vehicle),
            keys.vo(vehicle, cfg.name),
        )

    def on_detections(self, msg: dict[str, Any], _key: str) -> None:
        """Queue a Detections; a full inbox drops its oldest (counted ``dropped``)."""
        while True:
            try:
                self.inbox.put_nowait(msg)
                return
            except queue.Full:
                try:
                    self.inbox.get_nowait()
                    self.bus.stats.count("dropped")
                except queue.Empty:
                    pass

    def on_ekf(self, msg: dict[str, Any], _key: str) -> None:
        """Keep the newest EKF odometry."""
        with self._lock:
            self.ekf = msg

    def on_camera_info(self, msg: dict[str, Any], key: str) -> None:
        """Hand a CameraInfo's K to the estimator (multitag)."""
        target = getattr(self.est, "inner", self.est)
        if not hasattr(target, "set_camera"):
            return
        try:
            cam = CameraModel.from_message(msg)
        except TagvioError as err:
            self.bus.bad_input(key, WireError(f"unusable CameraInfo: {err}", kind="camera_info"))
            return
        if target.camera is None or not np.array_equal(target.camera.K, cam.K):
            target.set_camera(cam)

    def handle(self, det: dict[str, Any]) -> dict[str, Any] | None:
        """Estimate one frame; a message the estimator cannot use is counted, never fatal."""
        with self._lock:
            ekf = self.ekf
        try:
            out = self.est.update(det, ekf)
        except (KeyError, TypeError, ValueError, IndexError, np.linalg.LinAlgError) as err:
            self.bus.bad_input(
                keys.detections(self.bus.vehicle), WireError(f"unusable Detections: {err}", kind="semantic")
            )
            return None
        inner = getattr(self.est, "inner", self.est)
        for flag in getattr(inner, "last_flags", []):
            self.bus.stats.count(flag)
        for line in getattr(inner, "last_events", []):
            log.warning("%s", line)
        self.bus.stats.observe_ms("estimate", out["compute_ms"])
        self.bus.stats.count("poses" if out["valid"] else "no_pose")
        return out

    def run(self, stop: threading.Event) -> int:
        """Estimate queued Detections until ``stop`` is set."""
        while not stop.is_set():
            try:
                det = self.inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            self.publish(det)
        return 0

    def publish(self, det: dict[str, Any]) -> None:
        """Estimate one Detections and publish the VisionPose (an invalid one is never published)."""
        out = self.handle(det)
        if out is None:
            return
        out["seq"] = self.pub.next_seq()
        out["source"] = self.bus.source
        try:
            self.pub.put(out)
        except WireError as err:  # our own bug; count it, never publish a bad pose
            self.bus.stats.count("bad_output")
            log.error("estimator %s: output failed validation: %s", self.cfg.name, err)
        self.bus.stats.observe_ms("age", (time.time_ns() - det["stamp_ns"]) / 1e6)

    def close(self) -> None:
        """Nothing native to free (the Bus undeclares the subscriptions)."""


def _instance(a: argparse.Namespace, st: Setup) -> str:
    return str(a.instance or f"estimator-{st.cfg.name}")


def _build(st: Setup, bus: Bus) -> EstimatorService:
    svc = EstimatorService(st.cfg, st.est, bus)
    svc.declare(st.camera)
    return svc


SERVICE = ServiceDef("estimator", _parser, setup, _build, _instance)


def main(argv: Sequence[str]) -> int:
    """``tagvio run estimator``: run until SIGINT/SIGTERM; exit 0, 2 on a bad config."""
    return service_main(SERVICE, argv)
