"""``tagvio run detector``: Frames in, Detections out, over Zenoh (a thin adapter over core.py).

Subscribes ``tagvio/<v>/camera/<c>/image`` latest-only (a slow detector skips frames, never
queues), takes the calibration from ``tagvio/<v>/camera/<c>/info`` (queried once at start,
then every update), publishes ``tagvio/<v>/detections`` and Health. See README.md.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import yaml

from services.detector.config import Config, load
from services.detector.libapriltag import Building
from tagvio import keys
from tagvio.config import parse_overrides
from tagvio.errors import TagvioError, WireError
from tagvio.service import ServiceDef, service_main
from tagvio.tagmap import TagMap, load_map, parse_map

if TYPE_CHECKING:
    from services.detector.core import DetectorCore, DetectorStats
    from tagvio.bus import Bus
    from tagvio.camera_model import CameraModel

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


@dataclass(frozen=True)
class Setup:
    """What the detector has before its session opens (a bad config or map fails here)."""

    cfg: Config
    tag_map: TagMap | None
    building: Building | None
    camera: CameraModel | None


def setup(a: argparse.Namespace) -> Setup:
    """Config, map, calibration; and the family's decode table starts building in a thread.

    Start-up is ordered for a fast restart (README, "Start-up"): the table (~0.24 s of C that
    releases the GIL) builds from the moment family and max_hamming are known (a map file or
    ``family``), while service_main imports zenoh and opens the session and ``build``
    subscribes and asks for the CameraInfo; so the first frame after the table is ready is
    detected, with poses. (A served map is known only once the session is open: the table
    is built after it then.)
    """
    overrides = parse_overrides(a.set)
    if a.map:
        overrides["map"] = a.map
    if a.camera:
        overrides["camera"] = a.camera
    cfg = load(a.config, overrides)
    tag_map = load_map(cfg.map) if cfg.map else None
    building = Building(cfg.family_for(tag_map), cfg.max_hamming) if cfg.map or cfg.family else None
    from tagvio.camera_model import load_camera

    camera = load_camera(cfg.camera_file) if cfg.camera_file else None
    return Setup(cfg, tag_map, building, camera)


class DetectorService:
    """The running detector on one Bus: Frames in, Detections out (see the module docstring)."""

    def __init__(self, st: Setup, bus: Bus) -> None:
        # imported here, not at the top, so that the table builds meanwhile (~0.1 s of imports)
        from services.detector.core import DetectorCore

        cfg, vehicle = st.cfg, bus.vehicle
        self.cfg, self.bus = cfg, bus
        self.have_info = threading.Event()
        self._closed = threading.Event()
        if st.camera is not None:
            self.have_info.set()
        self.info_key = keys.camera_info(vehicle, cfg.camera)
        self.image_key = keys.image(vehicle, cfg.camera)
        self.infos = _Latest()
        bus.subscribe(self.info_key, lambda msg, _key: self.infos.put(msg), expect=CAMERA_INFO)
        threading.Thread(target=self._query_info, name="detector-camera-info", daemon=True).start()
        self.sub = bus.subscribe_latest(self.image_key, expect=FRAME)
        self.pub = bus.publisher(keys.detections(vehicle))
        tag_map = st.tag_map if cfg.map else _served_map(cfg, bus, vehicle)
        built = st.building.result() if st.building is not None else None
        self.core = DetectorCore(cfg, tag_map, st.camera, source=bus.source, built=built)
        self._seen: dict[str, int] = {}
        self._size: tuple[int, int] | None = None
        log.info(
            "detector %s: %s on %s, map %s, camera %s",
            bus.source,
            self.core.family,
            self.image_key,
            f"{len(tag_map)} tags" if tag_map else "none",
            "from file" if st.camera else "waiting for CameraInfo",
        )

    def _query_info(self) -> None:
        """Ask for the latched CameraInfo until one arrives.

        Asked at once (Bus.get retries the empty answers of a session that just opened),
        then once a second (the camera may start after the detector); updates come by the
        subscription.
        """
        while not (self._closed.is_set() or self.have_info.is_set() or self.bus.closed):
            got = self.bus.get(self.info_key, expect=CAMERA_INFO, timeout=self.cfg.camera_info_timeout_s)
            if got is not None:
                self.infos.put(got)
                return
            self._closed.wait(1.0)

    def run(self, stop: threading.Event) -> int:
        """Detect the newest frame, again and again, until ``stop`` is set."""
        while not stop.is_set():
            _state(self.bus, self.core, self._size)
            frame = self.sub.recv(timeout=0.2)
            self._take_info()  # a CameraInfo that came before the frame is used for it
            if frame is not None:
                self.handle(frame)
        return 0

    def _take_info(self) -> None:
        from tagvio.camera_model import CameraModel

        info = self.infos.take()
        if info is None:
            return
        try:
            self.core.set_camera(CameraModel.from_message(info))
            self.have_info.set()
        except TagvioError as err:
            self.bus.bad_input(self.info_key, WireError(f"unusable CameraInfo: {err}", kind="camera_info"))

    def handle(self, frame: dict[str, Any]) -> None:
        """One Frame -> one Detections (published); a bad frame or a failed detect is counted."""
        from services.detector.core import FrameError, frame_to_gray

        bus, cfg = self.bus, self.cfg
        t0 = time.perf_counter()
        self._size = (frame["width"], frame["height"])
        try:
            gray = frame_to_gray(frame)
        except FrameError as err:
            bus.bad_input(self.image_key, WireError(str(err), kind="frame"))
            return
        try:
            msg = self.core.detect(
                gray,
                stamp_ns=frame["stamp_ns"],
                seq=self.pub.next_seq(),
                frame_seq=frame["seq"],
                camera_name=frame["camera"],
            )
            self.pub.put(msg, check=cfg.validate_output)
        except (TagvioError, ValueError) as err:
            bus.stats.count("detect_error")
            if bus.stats.counter("detect_error") == 1:
                log.exception("detector %s: frame %s failed: %s", bus.source, frame["seq"], err)
            return
        bus.stats.observe_ms("detect", msg["detector_ms"])
        bus.stats.observe_ms("process", (time.perf_counter() - t0) * 1e3)
        age_ms = (time.time_ns() - frame["stamp_ns"]) / 1e6
        if age_ms >= 0.0:
            bus.stats.observe_ms("age", age_ms)
        else:  # a capture stamp from the future: camera and detector clocks disagree
            bus.stats.count("stamp_in_future")
        _mirror(self.core.stats, self._seen, bus)

    def close(self) -> None:
        """Stop the CameraInfo query and free the C detector."""
        self._closed.set()
        self.core.close()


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


SERVICE = ServiceDef("detector", _parser, setup, DetectorService)


def main(argv: Sequence[str]) -> int:
    """``tagvio run detector``: run until SIGINT/SIGTERM; exit 0, 2 on a bad config or map."""
    return service_main(SERVICE, argv)
