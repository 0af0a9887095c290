"""``tagvio run viz``: subscribe to a vehicle's keys and feed the Rerun view (services/viz/core.py).

A thin adapter. Zenoh callbacks only append to a bounded queue, so the viz never slows a
publisher; images come through a latest-only subscriber (a Zenoh ring of one) that is read,
and decoded, only when an image is due (``image_rate_hz``), so frames never queue and the
ones not shown cost no decoding. One logging thread owns the RecordingStream. See README.md.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil
import rerun as rr
import yaml

from services.viz.config import Config
from services.viz.core import VizLogger, default_blueprint
from tagvio import keys
from tagvio.bus import Bus, LatestSubscriber
from tagvio.camera_model import CameraModel
from tagvio.config import load_config, parse_overrides
from tagvio.errors import ConfigError, TagvioError
from tagvio.service import ServiceDef, service_main
from tagvio.tagmap import TagMap, load_map, parse_map
from tagvio.vehicle import load_vehicle

log = logging.getLogger("tagvio.viz")

SUBSCRIBED = ("detections", "vo", "ekf", "setpoint", "truth", "info")


class _Gauges:
    """Instantaneous values published through Health counters (counted as deltas)."""

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._last: dict[str, int] = {}

    def set(self, name: str, value: int) -> None:
        value = max(0, int(value))
        delta = value - self._last.get(name, 0)
        if delta:
            self._bus.stats.count(name, delta)
            self._last[name] = value


class VizService:
    """Subscriptions, the bounded queue and the logging loop around one VizLogger."""

    def __init__(
        self, cfg: Config, bus: Bus, rec: rr.RecordingStream, viz: VizLogger, blueprint: Any = None
    ) -> None:
        self.cfg = cfg
        self.blueprint = blueprint
        self.segment = 0
        self.bus = bus
        self.rec = rec
        self.viz = viz
        self.queue: deque[tuple[str, dict[str, Any], int]] = deque()
        self.frames: LatestSubscriber | None = None
        self.wake = threading.Event()
        self.stop = threading.Event()
        self.gauges = _Gauges(bus)
        self.proc = psutil.Process()

    # -- callbacks (Zenoh threads): never block, never log to Rerun -------------------------

    def on_message(self, msg: dict[str, Any], key: str) -> None:
        """Queue a message for the logging thread; the oldest is dropped when the queue is full."""
        if len(self.queue) >= self.cfg.queue_max:
            try:
                self.queue.popleft()
                self.bus.stats.count("dropped_queue")
            except IndexError:  # drained concurrently
                pass
        self.queue.append((key, msg, time.time_ns()))
        self.wake.set()

    def subscribe(self, vehicle: str) -> None:
        """Declare every subscription of this vehicle."""
        b, cam = self.bus, self.cfg.camera
        if self.cfg.images and self.cfg.image_rate_hz > 0:
            self.frames = b.subscribe_latest(keys.image(vehicle, cam), expect="tagvio.Frame/1")
        b.subscribe(keys.camera_info(vehicle, cam), self.on_message, expect="tagvio.CameraInfo/1")
        b.subscribe(keys.detections(vehicle), self.on_message, expect="tagvio.Detections/1")
        if self.cfg.estimators:
            for name in self.cfg.estimators:
                b.subscribe(keys.vo(vehicle, name), self.on_message, expect="tagvio.VisionPose/1")
        else:
            b.subscribe(f"{keys.root(vehicle)}/vo/*", self.on_message, expect="tagvio.VisionPose/1")
        b.subscribe(keys.ekf_odometry(vehicle), self.on_message, expect="tagvio.Odometry/1")
        b.subscribe(keys.setpoint(vehicle), self.on_message, expect="tagvio.Setpoint/1")
        b.subscribe(keys.truth(vehicle), self.on_message, expect="tagvio.Truth/1")

    # -- the logging thread -------------------------------------------------------------

    def _log_one(self, key: str, msg: dict[str, Any], recv_ns: int, what: str) -> None:
        t0 = time.perf_counter()
        try:
            done = self.viz.handle(key, msg, recv_ns)
        except (KeyError, TypeError, ValueError, TagvioError) as err:  # valid wire, unusable content
            self.bus.stats.count("log_error")
            log.warning("viz: cannot show %s message from %s: %s", what, key, err)
            return
        self.bus.stats.observe_ms("log_ms", (time.perf_counter() - t0) * 1e3)
        self.bus.stats.observe_ms("queue_wait_ms", (time.time_ns() - recv_ns) / 1e6)
        if done:
            self.bus.stats.tick("logged")

    def step(self, budget_s: float = 0.05) -> int:
        """Log what was queued when called, for at most ``budget_s``; the number handled.

        Not "until the queue is empty": when messages arrive as fast as they are logged (a
        starved core), that loop never ended, and the run loop's segment rotation, images
        and Health gauges never came (a kill_viz test on one loaded core: a 2 s segment
        closed after 27 s). What is left waits for the next call.
        """
        n = 0
        end = time.perf_counter() + budget_s
        for _ in range(len(self.queue)):
            if self.stop.is_set() or not self.queue or (n and time.perf_counter() > end):
                break
            key, msg, recv_ns = self.queue.popleft()
            self._log_one(key, msg, recv_ns, msg.get("schema", "?"))
            n += 1
        return n

    def take_frame(self) -> bool:
        """Log the newest image, if any (older ones were overwritten in the ring: ``dropped``)."""
        if self.frames is None:
            return False
        msg = self.frames.recv(timeout=0.0)
        if msg is None:
            return False
        before = self.viz.counts.get("frames_logged", 0)
        self._log_one(self.frames.key, msg, time.time_ns(), "Frame")
        if self.viz.counts.get("frames_logged", 0) == before:
            self.bus.stats.count("frames_skipped")
            return False
        return True

    def rotate(self) -> Path:
        """Close the current .rrd (its footer is written) and continue in the next segment."""
        self.segment += 1
        base = Path(self.cfg.rrd_path)
        path = base.with_name(f"{base.stem}-{self.segment:03d}{base.suffix or '.rrd'}")
        self.rec.save(path, default_blueprint=self.blueprint)
        self.viz.relog_static()
        self.bus.stats.count("rrd_segments")
        log.info("viz: continuing in %s", path)
        return path

    def run(self, duration_s: float | None = None) -> None:
        """The logging loop until stop (or ``duration_s``); health gauges once a second."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        next_gauge = next_frame = 0.0
        seg_s = self.cfg.rrd_segment_s if self.cfg.mode == "save" else 0.0
        next_rotate = time.monotonic() + seg_s if seg_s > 0 else None
        self.bus.stats.set_state("ok")
        while not self.stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if not self.queue:  # (a backlog left by step()'s budget goes on at once)
                self.wake.wait(0.02)
            self.wake.clear()
            self.step()
            now = time.monotonic()
            if now >= next_frame and self.take_frame():
                next_frame = now + 1.0 / self.cfg.image_rate_hz
            if next_rotate is not None and now >= next_rotate:
                # the next segment counts from the end of this rotation: re-logging the map
                # into the new file took 6-10 s on a loaded core, and rotations came back to back
                self.rotate()
                next_rotate = time.monotonic() + seg_s
            if now >= next_gauge:
                next_gauge = now + 1.0
                depth = len(self.queue)
                self.gauges.set("queue_len", depth)
                self.gauges.set("rss_mb", self.proc.memory_info().rss // (1024 * 1024))
                if depth > self.cfg.queue_max // 2:
                    self.bus.stats.set_state("degraded", f"logging backlog {depth} messages")
                else:
                    self.bus.stats.set_state("ok")


def _get_map(cfg: Config, bus: Bus, vehicle: str) -> TagMap | None:
    if cfg.map_path:
        return load_map(cfg.map_path)
    raw = bus.get_bytes(keys.map_key(vehicle), timeout=2.0)
    if raw is None:
        log.warning(
            "viz: no map (set map_path or run a service serving %s); tags not shown", keys.map_key(vehicle)
        )
        return None
    try:
        return parse_map(yaml.safe_load(raw.decode()), source=keys.map_key(vehicle))
    except (UnicodeDecodeError, yaml.YAMLError, TagvioError) as err:
        log.warning("viz: the map served on %s is unusable: %s", keys.map_key(vehicle), err)
        return None


def open_sink(cfg: Config, rec: rr.RecordingStream, blueprint: Any) -> str:
    """Connect the recording to its sink by ``cfg.mode``; returns a description."""
    if cfg.mode == "save":
        Path(cfg.rrd_path).parent.mkdir(parents=True, exist_ok=True)
        rec.save(cfg.rrd_path, default_blueprint=blueprint)
        return f"writing {cfg.rrd_path}"
    if cfg.mode == "spawn":
        rec.spawn(port=cfg.grpc_port, memory_limit=cfg.memory_limit, default_blueprint=blueprint)
        return f"spawned a viewer on port {cfg.grpc_port} (memory limit {cfg.memory_limit})"
    if cfg.mode == "connect":
        rec.connect_grpc(cfg.url, default_blueprint=blueprint)
        return f"streaming to {cfg.url}"
    url = rec.serve_grpc(
        grpc_port=cfg.grpc_port, default_blueprint=blueprint, server_memory_limit=cfg.memory_limit
    )
    rr.serve_web_viewer(web_port=cfg.web_port, open_browser=False, connect_to=url)
    return f"serving {url} and a web viewer on http://127.0.0.1:{cfg.web_port}"


def build_arg_parser() -> argparse.ArgumentParser:
    """Command-line options of ``tagvio run viz``."""
    ap = argparse.ArgumentParser(prog="tagvio run viz", description="live Rerun view of a tagvio vehicle")
    ap.add_argument("--config", help="YAML config file (keys of services/viz/config.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="vehicle namespace (default uav0)")
    ap.add_argument("--mode", choices=["save", "spawn", "connect", "serve"], help="same as --set mode=...")
    ap.add_argument("--rrd", help="same as --set mode=save --set rrd_path=...")
    ap.add_argument("--url", help="same as --set mode=connect --set url=...")
    ap.add_argument("--map", help="same as --set map_path=...")
    ap.add_argument("--estimator", action="append", help="estimator name to show (repeatable; default all)")
    ap.add_argument("--duration", type=float, help="stop after this many seconds (tests, batch runs)")
    return ap


@dataclass(frozen=True)
class Setup:
    """The viewer's config and vehicle model (bad ones fail before any session: exit 2)."""

    cfg: Config
    vehicle_model: Any
    duration_s: float | None


def setup(a: argparse.Namespace) -> Setup:
    """Config from the options; ``nice`` applied (to the whole process: in a group, to all)."""
    over = parse_overrides(a.set)
    if a.mode:
        over["mode"] = a.mode
    if a.rrd:
        over.setdefault("mode", "save")
        over["rrd_path"] = a.rrd
    if a.url:
        over.setdefault("mode", "connect")
        over["url"] = a.url
    if a.map:
        over["map_path"] = a.map
    if a.estimator:
        over["estimators"] = list(a.estimator)
    cfg = load_config(Config, a.config, overrides=over, env_prefix="TAGVIO_VIZ_")
    try:
        vehicle_model = load_vehicle(cfg.vehicle_model)
    except ConfigError as err:
        raise ConfigError(f"viz: vehicle_model: {err}") from err
    if cfg.nice:
        os.nice(cfg.nice)  # a viewer must never take the CPU from the pose path
    return Setup(cfg, vehicle_model, a.duration)


class VizRunning:
    """The viewer on a Bus: map and calibration fetched, the sink open, subscriptions declared."""

    def __init__(self, st: Setup, bus: Bus) -> None:
        cfg, v = st.cfg, bus.vehicle
        self.duration_s = st.duration_s
        tag_map = _get_map(cfg, bus, v)
        info = bus.get(keys.camera_info(v, cfg.camera), expect="tagvio.CameraInfo/1", timeout=1.0)
        camera = CameraModel.from_message(info) if info else None
        # a file gains nothing from 200 ms chunks: 1 s batches mean fewer, larger chunks
        batcher = rr.ChunkBatcherConfig(flush_tick=1.0) if cfg.mode == "save" else None
        self.rec = rr.RecordingStream(
            "tagvio", recording_id=f"tagvio-{v}-{time.time_ns()}", batcher_config=batcher
        )
        blueprint = default_blueprint(tag_map, camera)
        where = open_sink(cfg, self.rec, blueprint)
        self.viz = VizLogger(
            self.rec,
            tag_map,
            camera=camera,
            T_BC=st.vehicle_model.T_BC,
            config=cfg,
            vehicle_size_m=st.vehicle_model.size_m,
        )
        self.viz.log_map()
        if info:
            self.viz.log_camera_info(info)
        self.svc = VizService(cfg, bus, self.rec, self.viz, blueprint)
        self.svc.subscribe(v)
        log.info("viz: vehicle %s, %s", v, where)

    def run(self, stop: threading.Event) -> int:
        """Log until ``stop`` (or ``--duration``)."""
        self.svc.stop = stop
        self.svc.run(self.duration_s)
        return 0

    def close(self) -> None:
        """Finish the recording (the .rrd footer) and disconnect the sink."""
        self.viz.finish()
        self.rec.flush(timeout_sec=5.0)
        self.rec.disconnect()


SERVICE = ServiceDef("viz", build_arg_parser, setup, VizRunning)


def main(argv: Sequence[str]) -> int:
    """Entry point: parse, open the bus and the sink, log until SIGINT/SIGTERM; 2 on a bad config."""
    return service_main(SERVICE, argv)
