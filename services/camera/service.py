"""``tagvio run camera``: publish Frames and CameraInfo from a simulated or real camera.

Thin adapter: config -> source (services/camera/sources.py, or the renderer for ``sim``)
-> FrameEncoder (core.py) -> Zenoh. See README.md for keys, config and failure behaviour.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_for
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.camera.config import Config
from services.camera.core import (
    DueTruth,
    FrameEncoder,
    FrameSchedule,
    SimCamera,
    SourcePolicy,
    camera_info_message,
    scaled_camera,
)
from services.camera.sources import CaptureSource, ImageSource, SourceError
from tagvio import keys, wire
from tagvio.camera_model import CameraModel, load_camera
from tagvio.clock import WallClock
from tagvio.config import load_config, parse_overrides
from tagvio.service import ServiceDef, service_main
from tagvio.vehicle import load_vehicle

if TYPE_CHECKING:
    from tagvio.render import Renderer

log = logging.getLogger("tagvio.camera")
REPO = Path(__file__).resolve().parent.parent.parent
DEFAULT_CAMERA_INFO = REPO / "configs" / "cameras" / "default.yaml"
END_LINGER_S = 0.5
"""Pause before exiting at the end of input so the last frames leave the session."""


def _parser() -> argparse.ArgumentParser:
    """Command-line options of the service."""
    ap = argparse.ArgumentParser(prog="tagvio run camera", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="YAML config file (keys of services/camera/config.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="key namespace tagvio/<v>/...")
    ap.add_argument("--source", choices=("sim", "device", "video", "images"), help="same as --set source=")
    ap.add_argument("--path", help="video file or image folder/glob (same as --set path=)")
    ap.add_argument("--camera-info", help="ROS camera_info YAML (same as --set camera_info=)")
    return ap


def _repo_path(p: str) -> Path:
    """A path as given, or relative to the repository when it does not exist as given."""
    path = Path(p)
    if path.exists() or path.is_absolute():
        return path
    return REPO / path


def resolve_calibration(cfg: Config, vehicle_calibration: str | None) -> CameraModel:
    """The camera model: camera_info, else the vehicle's calibration, else default.yaml."""
    if cfg.camera_info:
        return load_camera(_repo_path(cfg.camera_info))
    if vehicle_calibration:
        return load_camera(_repo_path(vehicle_calibration))
    return load_camera(DEFAULT_CAMERA_INFO)


def build_sim_renderer(cfg: Config, camera: CameraModel) -> Renderer:
    """The sim source's renderer, warmed up so that its first frame costs what any frame does.

    ``main`` runs this on a worker thread from the start, while the Zenoh session opens
    and the truth subscription is declared; the noise bank is drawn on one more thread
    meanwhile (numpy does that without the GIL). A restarted service thus has its
    renderer ready about when the first Truth arrives (README: start-up and recovery).
    """
    from tagvio.render import Effects, Renderer, noise_bank
    from tagvio.tagmap import load_map

    effects = Effects.from_settings(cfg)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="noise-bank") as pool:
        if effects.noise_sigma or effects.shot_noise:
            pool.submit(noise_bank, cfg.seed, camera.height, camera.width)
        renderer = Renderer(load_map(_repo_path(cfg.map)), camera, effects, seed=cfg.seed)
    renderer.warm_up()
    return renderer


class CameraService:
    """State of one running camera service: publishers, the calibration, the stop flag."""

    def __init__(
        self,
        cfg: Config,
        bus: Any,
        camera: CameraModel,
        T_BC: np.ndarray | None,
        build: Future[Renderer] | None = None,
    ) -> None:
        self.cfg = cfg
        self.build = build
        self.policy = SourcePolicy(cfg.on_failure, cfg.max_retries, cfg.retry_delay_s, cfg.on_end)
        self.bus = bus
        self.camera = camera
        self.T_BC = T_BC
        self.clock = WallClock()
        self.stop = threading.Event()
        v = bus.vehicle
        self.encoder = FrameEncoder(cfg.camera, cfg.encoding, cfg.jpeg, cfg.jpeg_quality)
        heavy = not (cfg.rate_hz == 0 and cfg.source in ("images", "video"))
        self.image_key = keys.image(v, cfg.camera)
        self.frame_pub = bus.publisher(self.image_key, heavy=heavy)
        self.info_key = keys.camera_info(v, cfg.camera)
        self.info_pub = bus.publisher(self.info_key)
        self.health_pub = bus.publisher(keys.health(v, bus.source))
        self._info_seq = 0
        self._next_info = 0.0
        self._size_checked = False
        bus.serve(self.info_key, self.info_bytes)

    # -- CameraInfo ---------------------------------------------------------------------

    def info_message(self) -> dict[str, Any]:
        """A fresh CameraInfo of the current calibration."""
        self._info_seq += 1
        return camera_info_message(
            self.camera,
            name=self.cfg.camera,
            stamp_ns=self.clock.now_ns(),
            seq=self._info_seq,
            source=self.bus.source,
            T_BC=self.T_BC,
        )

    def info_bytes(self) -> bytes:
        """CameraInfo answer of the queryable (latched)."""
        return wire.encode(self.info_message())

    def tick_info(self) -> None:
        """Publish CameraInfo when its period has passed."""
        now = self.clock.monotonic()
        if now >= self._next_info:
            self.info_pub.put(self.info_message())
            self._next_info = now + self.cfg.info_period_s

    def health_now(self, state: str, message: str = "") -> None:
        """Set the state and publish a Health at once (a failure must not wait for the next tick)."""
        self.bus.stats.set_state(state, message)
        try:
            self.health_pub.put_bytes(wire.encode(self.bus.stats.snapshot(), check=False))
        except Exception as err:  # a dead session cannot report; the exit code still does
            log.warning("health publish failed: %s", err)

    # -- frames -------------------------------------------------------------------------

    def check_size(self, img: np.ndarray) -> None:
        """On the first frame: scale K if the calibration is for another image size."""
        if self._size_checked:
            return
        self._size_checked = True
        h, w = img.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            msg = (
                f"camera_info is {self.camera.width}x{self.camera.height} but frames are {w}x{h}: "
                "intrinsics scaled (calibrate this size for real use)"
            )
            log.warning(msg)
            self.camera = scaled_camera(self.camera, w, h)
            self.bus.stats.count("info_size_mismatch")
            self.health_now("degraded", msg)
            self._next_info = 0.0

    def publish(self, img: np.ndarray, stamp_ns: int, exposure_s: float | None = None) -> None:
        """Encode and publish one frame."""
        self.check_size(img)
        t0 = time.perf_counter()
        msg = self.encoder.encode(
            img,
            stamp_ns=stamp_ns,
            seq=self.frame_pub.next_seq(),
            source=self.bus.source,
            exposure_s=exposure_s,
        )
        self.frame_pub.put(msg, check=self.cfg.validate_output)
        self.bus.stats.observe_ms("encode_publish", (time.perf_counter() - t0) * 1e3)

    def wait_for_subscriber(self) -> bool:
        """Rate 0: wait (bounded) until someone subscribes to the images; True if someone did."""
        probe = self.bus.session.declare_publisher(self.image_key)
        try:
            deadline = time.monotonic() + self.cfg.wait_subscribers_s
            while not self.stop.is_set() and time.monotonic() < deadline:
                if probe.matching_status.matching:
                    return True
                self.tick_info()
                self.stop.wait(0.05)
            return False
        finally:
            probe.undeclare()

    # -- source loops ---------------------------------------------------------------------

    def run_sim(self, build: Future[Renderer]) -> int:
        """Render a frame for each due Truth until stopped.

        ``build`` (from ``build_sim_renderer``) may still be running: the subscription is
        declared first, and the newest Truth that arrived meanwhile makes the first frame
        as soon as the renderer is ready (core.DueTruth).
        """
        cfg = self.cfg
        slot = DueTruth(FrameSchedule(cfg.rate_hz))
        arrived = threading.Event()
        last_truth = [time.monotonic()]

        def on_truth(msg: dict[str, Any], _key: str) -> None:
            last_truth[0] = time.monotonic()
            if slot.put(msg):
                arrived.set()

        self.bus.subscribe(keys.truth(self.bus.vehicle), on_truth, expect="tagvio.Truth/1")
        self.health_now("starting", "building the renderer; waiting for sim/truth")
        while not wait_for([build], timeout=0.2).done:  # a stop request does not wait for the build
            self.tick_info()
            if self.stop.is_set():
                return 0
        T_BC = self.T_BC if self.T_BC is not None else np.eye(4)
        sim = SimCamera(build.result(), T_BC, cfg.rate_hz)
        if slot.start():
            arrived.set()
        skipped = 0
        while not self.stop.is_set():
            self.tick_info()
            if not arrived.wait(0.2):
                if time.monotonic() - last_truth[0] > 2.0 and self.bus.stats.state == "ok":
                    self.health_now("degraded", "no sim/truth for 2 s")
                continue
            arrived.clear()
            truth = slot.take()
            if truth is None:
                continue
            t0 = time.perf_counter()
            img, stamp = sim.frame(truth)
            self.bus.stats.observe_ms("render", (time.perf_counter() - t0) * 1e3)
            self.publish(img, stamp, cfg.exposure_s)
            if slot.skipped > skipped:  # rendering fell behind, or the truth stream jumped
                self.bus.stats.count("skipped_frames", slot.skipped - skipped)
                skipped = slot.skipped
            if self.bus.stats.state != "ok":
                self.health_now("ok")
        return 0

    def _open_source(self) -> Any:
        cfg = self.cfg
        loop = cfg.on_end == "loop"
        if cfg.source == "images":
            return ImageSource(cfg.path, cfg.encoding, loop=loop)
        if cfg.source == "video":
            return CaptureSource(str(_repo_path(cfg.path)), live=False, encoding=cfg.encoding, loop=loop)
        return CaptureSource(
            cfg.device,
            live=True,
            encoding=cfg.encoding,
            width=cfg.width,
            height=cfg.height,
            fps=cfg.fps,
            exposure=cfg.device_exposure,
        )

    def _fail(self, err: Exception, attempt: int) -> bool:
        """Report a source failure (core.SourcePolicy decides); True to retry, False to give up."""
        self.bus.stats.count("source_errors")
        verdict = self.policy.failure(err, attempt)
        self.health_now(verdict.state, verdict.message)
        if verdict.action == "retry":
            log.warning("source failed (%s); retry %d in %.1f s", err, attempt, verdict.delay_s)
            return not self.stop.wait(verdict.delay_s)
        log.error("source failed: %s", err)
        return False

    def _open(self, src: Any) -> bool:
        """Open the source, retrying as the policy says; False when it gave up (or was stopped)."""
        attempt = 0
        while True:
            try:
                src.open()
                return True
            except SourceError as err:
                attempt += 1
                if not self._fail(err, attempt):
                    return False

    def run_capture(self) -> int:
        """Device, video or images: read, publish, pace; handle the end and failures."""
        cfg = self.cfg
        src = self._open_source()
        if not self._open(src):
            return 0 if self.stop.is_set() else 1
        period = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else 0.0  # 0: as fast as subscribers keep up
        self.health_now("ok")
        if period == 0.0 and cfg.source in ("images", "video") and not self.wait_for_subscriber():
            log.warning("no subscriber after %.1f s; publishing anyway", cfg.wait_subscribers_s)
        try:
            return self._capture_loop(src, period)
        finally:
            src.close()

    def _capture_loop(self, src: Any, period: float) -> int:
        cfg = self.cfg
        attempt = 0
        next_t = time.monotonic()
        exposure = cfg.device_exposure if cfg.source == "device" and cfg.device_exposure else None
        while not self.stop.is_set():
            self.tick_info()
            try:
                cap = src.read()
            except SourceError as err:
                attempt += 1
                if not self._fail(err, attempt):
                    return 0 if self.stop.is_set() else 1
                src.close()
                try:
                    src.open()
                except SourceError as err2:
                    log.warning("reopen failed: %s", err2)
                continue
            if cap is None:
                return self._at_end()
            attempt = 0
            stamp = cap.stamp_ns if cap.stamp_ns is not None else self.clock.now_ns()
            self.publish(cap.image, stamp, exposure)
            if period > 0:
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:
                    self.bus.stats.count("late_frames")
                    next_t = time.monotonic()
                elif delay > 0:
                    self.stop.wait(delay)
        return 0

    def _at_end(self) -> int:
        verdict = self.policy.end(self.frame_pub.seq)
        self.health_now(verdict.state, verdict.message)
        if verdict.action == "hold":
            while not self.stop.wait(0.2):
                self.tick_info()
            return 0
        log.info("%s", verdict.message)
        self.stop.wait(END_LINGER_S)
        return verdict.code

    # -- the service ----------------------------------------------------------------------

    def run(self, stop: threading.Event) -> int:
        """The source's loop until it ends (as configured) or ``stop`` is set; the exit code."""
        self.stop = stop
        log.info(
            "camera %s: source %s, %dx%d %s%s on %s",
            self.cfg.camera,
            self.cfg.source,
            self.camera.width,
            self.camera.height,
            self.cfg.encoding,
            " (jpeg)" if self.cfg.jpeg else "",
            self.image_key,
        )
        return self.run_sim(self.build) if self.build is not None else self.run_capture()

    def close(self) -> None:
        """Nothing to free: the source closes with its loop, the Bus undeclares the rest."""


@dataclass(frozen=True)
class Setup:
    """The camera's config and calibration; for ``sim``, the renderer being built meanwhile."""

    cfg: Config
    camera: CameraModel
    T_BC: np.ndarray | None
    build: Future[Renderer] | None


def setup(a: argparse.Namespace) -> Setup:
    """Config, vehicle, calibration (ConfigError, exit 2); the sim's renderer starts building."""
    overrides = parse_overrides(a.set)
    for key, value in (("source", a.source), ("path", a.path), ("camera_info", a.camera_info)):
        if value:
            overrides[key] = value
    cfg = load_config(Config, a.config, overrides=overrides, env_prefix="TAGVIO_CAMERA_")
    vehicle = load_vehicle(cfg.vehicle) if cfg.vehicle else None
    camera = resolve_calibration(cfg, vehicle.camera_calibration if vehicle else None)
    build: Future[Renderer] | None = None
    if cfg.source == "sim":  # the textures are drawn while the session opens
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-renderer")
        build = pool.submit(build_sim_renderer, cfg, camera)
        pool.shutdown(wait=False)
    return Setup(cfg, camera, vehicle.T_BC if vehicle else None, build)


def _build(st: Setup, bus: Any) -> CameraService:
    return CameraService(st.cfg, bus, st.camera, st.T_BC, st.build)


SERVICE = ServiceDef("camera", _parser, setup, _build)


def main(argv: Sequence[str]) -> int:
    """Run the camera service until the source ends (as configured) or SIGINT/SIGTERM."""
    return service_main(SERVICE, argv)
