"""Config of the viz service (frozen, typed defaults; loaded by ``tagvio.config.load_config``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Mode = Literal["save", "spawn", "connect", "serve"]
BodySource = Literal["vo", "ekf", "truth"]


@dataclass(frozen=True)
class Config:
    """Every setting of the viz service and of its logging core (``VizLogger``).

    Attributes:
        mode: where the data goes: ``save`` an .rrd file, ``spawn`` a local viewer, ``connect``
            to a running viewer at ``url`` (gRPC), ``serve`` a gRPC server plus the web viewer.
        rrd_path: file written in ``save`` mode.
        rrd_segment_s: in ``save`` mode start a new file every this many seconds
            (``viz.rrd``, ``viz-001.rrd``, ...; 0 = one file). The Rerun SDK keeps the chunk
            index of the open file (its footer, needed by ``rerun rrd verify``) in memory until
            the file is closed, about 0.3-0.6 MB per second of a 20 Hz flight, so segments
            bound the service's memory. All segments share one recording id: open them together.
        url: the viewer's gRPC url in ``connect`` mode (``rerun+http://HOST:9876/proxy``).
        grpc_port: port of the gRPC server in ``serve`` mode (and of a spawned viewer).
        web_port: port of the web viewer in ``serve`` mode.
        memory_limit: memory cap of the viewer/server that holds the data (``spawn``: the
            viewer's ``--memory-limit``; ``serve``: the in-process server's limit); oldest data
            is dropped first when it is reached.
        camera: camera name (keys ``camera/<camera>/image`` and ``/info``).
        estimators: VisionPose instances to show (``vo/<name>``); empty = all of them.
        body_estimator: which estimator drives ``world/body`` when ``body_source`` is ``vo``
            (empty = the first one seen).
        body_source: which stream moves ``world/body`` (and so the camera frustum).
        map_path: tag map file; empty = query the ``map`` key of the vehicle.
        vehicle_model: vehicle preset or file giving T_BC when CameraInfo carries none.
        textures: tags as textured quads (tag bitmaps) instead of boxes coloured by size class.
        texture_px: pixels per tag bitmap cell in the texture atlas (nearest-neighbour upscale).
        images: log camera images at all.
        image_rate_hz: at most this many images per second are logged (latest-only).
        image_jpeg_quality: re-encode raw images as JPEG of this quality (1..100) to bound
            memory; 0 logs raw pixels.
        trajectory_rate_hz: how often the trajectory line strips are re-logged.
        trajectory_max_points: points kept per trajectory (halved by decimation when full).
        cov_sigma: covariance ellipsoid radius in standard deviations.
        nice: added to the process's scheduling niceness at start (``os.nice``): the view
            yields the CPU to the pose path (camera, detector, estimator, px4bridge) when they
            share a machine. 0 leaves it unchanged.
        queue_max: messages buffered between the subscriber callbacks and the logging
            thread; beyond it the oldest are dropped (counted ``dropped_queue``).
    """

    mode: Mode = "spawn"
    rrd_path: str = "viz.rrd"
    rrd_segment_s: float = 120.0
    url: str = "rerun+http://127.0.0.1:9876/proxy"
    grpc_port: int = 9876
    web_port: int = 9090
    memory_limit: str = "1GiB"
    camera: str = "down"
    estimators: tuple[str, ...] = ()
    body_estimator: str = ""
    body_source: BodySource = "vo"
    map_path: str = ""
    vehicle_model: str = "qr01"
    textures: bool = True
    texture_px: int = 4
    images: bool = True
    image_rate_hz: float = 5.0
    image_jpeg_quality: int = 80
    trajectory_rate_hz: float = 2.0
    trajectory_max_points: int = 4000
    cov_sigma: float = 3.0
    queue_max: int = 2000
    nice: int = 10

    def __post_init__(self) -> None:
        if self.image_rate_hz < 0 or self.trajectory_rate_hz <= 0:
            raise ValueError("image_rate_hz must be >= 0 and trajectory_rate_hz > 0")
        if not 0 <= self.image_jpeg_quality <= 100:
            raise ValueError("image_jpeg_quality must be in 0..100")
        if self.trajectory_max_points < 2 or self.queue_max < 1 or self.texture_px < 1:
            raise ValueError("trajectory_max_points >= 2, queue_max >= 1, texture_px >= 1")
        if not 0 <= self.nice <= 19:
            raise ValueError("nice must be in 0..19")
        if self.rrd_segment_s < 0:
            raise ValueError("rrd_segment_s must be >= 0")
        if self.cov_sigma <= 0:
            raise ValueError("cov_sigma must be > 0")
