"""``tagvio run detector``: Frames in, Detections out, over Zenoh (a thin adapter over core.py).

Subscribes ``tagvio/<v>/camera/<c>/image`` latest-only (a slow detector skips frames, never
queues), takes the calibration from ``tagvio/<v>/camera/<c>/info`` (queried once at start,
then every update), publishes ``tagvio/<v>/detections`` and Health. See README.md.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import yaml

from services.detector.config import Config, load
from services.detector.libapriltag import Building
from tagvio import keys
from tagvio.config import parse_overrides
from tagvio.errors import TagvioError, WireError
from tagvio.tagmap import TagMap, load_map, parse_map

if TYPE_CHECKING:
    from services.detector.core import DetectorCore, DetectorStats
    from tagvio.bus import Bus

log = logging.getLogger("tagvio.detector")

FRAME = "tagvio.Frame/1"
CAMERA_INFO = "tagvio.CameraInfo/1"


class _Latest:
    """The newest CameraInfo handed over from the subscriber thread to the detect loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._msg: dict[str, Any] | None = None

    def put(self, msg: dict[str, Any]) -> None:
        with self._lock:
            self._msg = msg

    def take(self) -> dict[str, Any] | None:
        with self._lock:
            msg, self._msg = self._msg, None
            return msg


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tagvio run detector", description="AprilTag detector service")
    ap.add_argument("--config", help="config YAML (native or the seed's apriltag_ros parameters)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="vehicle namespace (default uav0)")
    ap.add_argument("--instance", help="service instance name (Health key), default 'detector'")
    ap.add_argument("--map", help="tag map file (same as --set map=FILE)")
    ap.add_argument("--camera", help="camera name (same as --set camera=NAME)")
    return ap


def _served_map(cfg: Config, bus: Bus, vehicle: str) -> TagMap | None:
    raw = bus.get_bytes(keys.map_key(vehicle), timeout=cfg.map_timeout_s)
    if raw is None:
        log.warning("no map file and none served on %s: every id kept", keys.map_key(vehicle))
        return None
    try:
        return parse_map(yaml.safe_load(raw.decode("utf-8")), keys.map_key(vehicle))
    except (TagvioError, yaml.YAMLError, UnicodeDecodeError) as err:
        bus.bad_input(keys.map_key(vehicle), WireError(f"served map unusable: {err}", kind="map"))
        return None


def _mirror(stats: DetectorStats, seen: dict[str, int], bus: Bus) -> None:
    """Copy the core's counters into Health as increments."""
    for name in (
        "unknown_ids",
        "low_margin",
        "pose_failed",
        "undistort_failed",
        "camera_size_mismatch",
        "tags",
        "frames",
    ):
        value = getattr(stats, name)
        if value != seen.get(name, 0):
            bus.stats.count(name, value - seen.get(name, 0))
            seen[name] = value


def run(cfg: Config, vehicle: str, instance: str | None, stop: threading.Event) -> int:
    """The service loop until ``stop`` is set.

    Start-up is ordered for a fast restart (README, "Start-up"): the family's decode table
    (~0.24 s of C that releases the GIL) is built in a thread from the moment family and
    max_hamming are known (a map file or ``family``), while this thread imports cv2 and zenoh,
    opens the session, subscribes and asks for the CameraInfo; so the first frame after the
    table is ready is detected, with poses. (A served map is known only once the session is
    open: the table is built after it then.)
    """
    tag_map = load_map(cfg.map) if cfg.map else None
    building = Building(cfg.family_for(tag_map), cfg.max_hamming) if cfg.map or cfg.family else None
    # imported here, not at the top, so that the table builds meanwhile (~0.1 s of imports)
    from services.detector.core import DetectorCore, FrameError, frame_to_gray
    from tagvio import wire
    from tagvio.bus import Bus
    from tagvio.camera_model import CameraModel, load_camera

    camera = load_camera(cfg.camera_file) if cfg.camera_file else None
    have_info = threading.Event()
    if camera is not None:
        have_info.set()
    with Bus("detector", vehicle=vehicle, instance=instance) as bus:
        info_key = keys.camera_info(vehicle, cfg.camera)
        image_key = keys.image(vehicle, cfg.camera)
        infos = _Latest()
        bus.subscribe(info_key, lambda msg, _key: infos.put(msg), expect=CAMERA_INFO)

        def query_info() -> None:
            # the latched CameraInfo: asked at once (Bus.get retries the empty answers of a
            # session that just opened), then once a second until one arrives (the camera may
            # start after the detector); updates come by the subscription. (The bus closes
            # under it if start-up fails.)
            while not (stop.is_set() or have_info.is_set() or bus.closed):
                got = bus.get(info_key, expect=CAMERA_INFO, timeout=cfg.camera_info_timeout_s)
                if got is not None:
                    infos.put(got)
                    return
                stop.wait(1.0)

        threading.Thread(target=query_info, name="detector-camera-info", daemon=True).start()
        sub = bus.subscribe_latest(image_key, expect=FRAME)
        pub = bus.publisher(keys.detections(vehicle))
        if not cfg.map:
            tag_map = _served_map(cfg, bus, vehicle)
        built = building.result() if building is not None else None
        core = DetectorCore(cfg, tag_map, camera, source=bus.source, built=built)
        bus.start_health()
        seen: dict[str, int] = {}
        size: tuple[int, int] | None = None
        log.info(
            "detector %s: %s on %s, map %s, camera %s",
            bus.source,
            core.family,
            image_key,
            f"{len(tag_map)} tags" if tag_map else "none",
            "from file" if camera else "waiting for CameraInfo",
        )
        while not stop.is_set():
            info = infos.take()
            if info is not None:
                try:
                    core.set_camera(CameraModel.from_message(info))
                    have_info.set()
                except TagvioError as err:
                    bus.bad_input(info_key, WireError(f"unusable CameraInfo: {err}", kind="camera_info"))
            _state(bus, core, size)
            frame = sub.recv(timeout=0.2)
            if frame is None:
                continue
            t0 = time.perf_counter()
            size = (frame["width"], frame["height"])
            try:
                gray = frame_to_gray(frame)
            except FrameError as err:
                bus.bad_input(image_key, WireError(str(err), kind="frame"))
                continue
            try:
                msg = core.detect(
                    gray,
                    stamp_ns=frame["stamp_ns"],
                    seq=pub.next_seq(),
                    frame_seq=frame["seq"],
                    camera_name=frame["camera"],
                )
                if cfg.validate_output:
                    pub.put(msg)
                else:
                    pub.put_bytes(wire.encode(msg, check=False))
                    bus.stats.tick("out:detections")
            except (TagvioError, ValueError) as err:
                bus.stats.count("detect_error")
                if bus.stats.counter("detect_error") == 1:
                    log.exception("detector %s: frame %s failed: %s", bus.source, frame["seq"], err)
                continue
            bus.stats.observe_ms("detect", msg["detector_ms"])
            bus.stats.observe_ms("process", (time.perf_counter() - t0) * 1e3)
            age_ms = (time.time_ns() - frame["stamp_ns"]) / 1e6
            if age_ms >= 0.0:
                bus.stats.observe_ms("age", age_ms)
            else:  # a capture stamp from the future: camera and detector clocks disagree
                bus.stats.count("stamp_in_future")
            _mirror(core.stats, seen, bus)
        core.close()
    return 0


def _state(bus: Bus, core: DetectorCore, size: tuple[int, int] | None) -> None:
    cam = core.camera
    if cam is None:
        bus.stats.set_state("degraded", "no CameraInfo yet: corners not undistorted, no poses")
    elif size is not None and size != (cam.width, cam.height):
        bus.stats.set_state(
            "degraded", f"frames {size[0]}x{size[1]} but CameraInfo {cam.width}x{cam.height}: no poses"
        )
    elif core.tag_map is None and core.config.tag_size <= 0.0:
        bus.stats.set_state("degraded", "no map and no tag_size: no poses")
    else:
        bus.stats.set_state("ok")


def main(argv: Sequence[str]) -> int:
    """Parse arguments, run until SIGINT/SIGTERM, exit 0 (1 on a bad config or map)."""
    a = _parser().parse_args(list(argv))
    overrides = parse_overrides(a.set)
    if a.map:
        overrides["map"] = a.map
    if a.camera:
        overrides["camera"] = a.camera
    cfg = load(a.config, overrides)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return run(cfg, a.vehicle, a.instance, stop)
