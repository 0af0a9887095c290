"""Configuration of the camera service (frozen; loaded by tagvio.config.load_config).

Env prefix ``TAGVIO_CAMERA_`` (e.g. ``TAGVIO_CAMERA_SOURCE=images``); ``--set key=value``
on the command line; the README lists every key.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Source = Literal["sim", "device", "video", "images"]


@dataclass(frozen=True)
class Config:
    """Every setting of the camera service (units in the names: s, hz)."""

    source: Source = "sim"
    camera: str = "down"  # camera name <c> in tagvio/<v>/camera/<c>/...
    camera_info: str = ""  # ROS camera_info YAML; "" = the vehicle's calibration, else default.yaml
    vehicle: str = "qr01"  # preset or vehicle file: T_BC (sim pose, CameraInfo.T_BC); "" = none
    encoding: Literal["mono8", "bgr8"] = "mono8"
    jpeg: bool = False  # send JPEG (of mono8 or bgr8) instead of raw pixels (WiFi offloading)
    jpeg_quality: int = 90  # 1..100
    rate_hz: float = 20.0  # sim/images/video frame rate; 0 = as fast as subscribers keep up
    info_period_s: float = 1.0  # CameraInfo republished this often (also served as a queryable)
    validate_output: bool = False  # schema-check each Frame before publishing (receivers validate anyway)
    # sim source
    map: str = "configs/maps/seed-737.yaml"
    exposure_s: float = 0.008
    noise_sigma: float = 2.0
    shot_noise: float = 0.0
    vignetting: float = 0.2
    gain_jitter: float = 0.0
    rolling_shutter_s: float = 0.0
    motion_blur: bool = True
    max_blur_samples: int = 16  # most sub-frames averaged per blurred frame (the renderer's Effects)
    seed: int = 0
    # device / video / images sources
    device: str = "0"  # VideoCapture index or device path
    path: str = ""  # video file, or a folder / glob of images
    width: int = 0  # requested capture size (device); 0 = the device's own
    height: int = 0
    fps: float = 0.0  # requested device fps; 0 = the device's own
    device_exposure: float = 0.0  # CAP_PROP_EXPOSURE value (driver units); 0 = automatic
    on_end: Literal["exit", "fail", "loop", "hold"] = "exit"  # video/images at their end
    on_failure: Literal["exit", "retry"] = "exit"  # device gone / unreadable file
    retry_delay_s: float = 1.0
    max_retries: int = 0  # 0 = retry forever
    wait_subscribers_s: float = 10.0  # rate 0: wait this long for a first subscriber

    def __post_init__(self) -> None:
        """Validate ranges."""
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.rate_hz < 0 or self.info_period_s <= 0:
            raise ValueError("rate_hz must be >= 0 and info_period_s > 0")
        if self.source == "sim" and self.rate_hz <= 0:
            raise ValueError("the sim source needs rate_hz > 0")
        if self.source in ("video", "images") and not self.path:
            raise ValueError(f"source {self.source} needs path (a file, folder or glob)")
        if self.max_blur_samples < 1:
            raise ValueError(f"max_blur_samples must be >= 1, got {self.max_blur_samples}")
        if self.retry_delay_s < 0 or self.max_retries < 0:
            raise ValueError("retry_delay_s and max_retries must be >= 0")
