"""Frame sources at the edge of the camera service: OpenCV devices, video files, image folders.

Each source has ``open()``, ``read() -> Captured | None`` (None = end of input) and
``close()``; a source that fails raises :class:`SourceError` (the service then reports it
in Health and exits or retries, as configured). No Zenoh here.
"""

from __future__ import annotations

import glob
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from tagvio.errors import TagvioError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")
# the most decoded pixels a looping ImageSource keeps (~1500 frames of 720x480 mono8)
LOOP_CACHE_BYTES = 512 * 2**20


class SourceError(TagvioError):
    """A frame source cannot deliver (device gone, unreadable file)."""


@dataclass(frozen=True)
class Captured:
    """One captured image: pixels, the capture stamp if the source knows it, and a label."""

    image: NDArray[np.uint8]
    stamp_ns: int | None = None
    label: str = ""


def _imread_flag(encoding: str) -> int:
    return cv2.IMREAD_GRAYSCALE if encoding == "mono8" else cv2.IMREAD_COLOR


def list_images(path: str) -> list[Path]:
    """Image files of a folder (sorted by name) or of a glob pattern (sorted)."""
    p = Path(path)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES]
    elif p.is_file():
        files = [p]
    else:
        files = [Path(f) for f in glob.glob(path) if Path(f).suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files)


class ImageSource:
    """Images of a folder or glob, decoded by OpenCV (mono8: IMREAD_GRAYSCALE, else IMREAD_COLOR).

    Looping, the images decoded in the first pass are kept (while they fit in
    :data:`LOOP_CACHE_BYTES`) and later passes play them from memory: a live camera hands
    over pixels, it does not decode files, and decoding the same PGM again each pass cost
    ~0.12 ms of CPU a frame (cv2.imread of a 720x480 PGM, warm), more than the pixel copy
    every Frame makes. A file that cannot be read is read (and fails) each pass as before.
    """

    def __init__(self, path: str, encoding: str = "mono8", loop: bool = False) -> None:
        self.path = path
        self.encoding = encoding
        self.loop = loop
        self.files: list[Path] = []
        self._i = 0
        self._cache: dict[int, NDArray[np.uint8]] = {}
        self._cached_bytes = 0

    def open(self) -> None:
        """List the files; SourceError when there are none."""
        self.files = list_images(self.path)
        if not self.files:
            raise SourceError(f"no images at {self.path!r} (a folder, file or glob of {IMAGE_SUFFIXES})")
        self._i = 0
        self._cache.clear()
        self._cached_bytes = 0

    def read(self) -> Captured | None:
        """The next image, or None after the last one (unless looping)."""
        if self._i >= len(self.files):
            if not self.loop:
                return None
            self._i = 0
        i = self._i
        f = self.files[i]
        self._i += 1
        img = self._cache.get(i)
        if img is None:
            img = self._decode(f)
            if self.loop and self._cached_bytes + img.nbytes <= LOOP_CACHE_BYTES:
                img.setflags(write=False)  # shared by every pass: nobody may draw on it
                self._cache[i] = img
                self._cached_bytes += img.nbytes
        return Captured(img, None, f.name)

    def _decode(self, f: Path) -> NDArray[np.uint8]:
        img = cv2.imread(str(f), _imread_flag(self.encoding))
        if img is None:
            raise SourceError(f"{f}: not a readable image")
        return np.asarray(img, dtype=np.uint8)

    def close(self) -> None:
        """Drop the loop's decoded images."""
        self._cache.clear()
        self._cached_bytes = 0


class CaptureSource:
    """A cv2.VideoCapture over a device index/path (``live``) or a video file."""

    def __init__(
        self,
        target: str,
        *,
        live: bool,
        encoding: str = "mono8",
        width: int = 0,
        height: int = 0,
        fps: float = 0.0,
        exposure: float = 0.0,
        loop: bool = False,
    ) -> None:
        self.target = target
        self.live = live
        self.encoding = encoding
        self.width, self.height, self.fps, self.exposure = width, height, fps, exposure
        self.loop = loop
        self._cap: cv2.VideoCapture | None = None

    def open(self) -> None:
        """Open the device or file; SourceError if OpenCV cannot."""
        arg: int | str = int(self.target) if self.target.isdigit() else self.target
        if not self.live and not Path(self.target).exists():
            raise SourceError(f"video file {self.target!r} does not exist")
        cap = cv2.VideoCapture(arg)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"cannot open {'device' if self.live else 'video'} {self.target!r}")
        if self.live:
            if self.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
            if self.exposure:
                cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
                cap.set(cv2.CAP_PROP_EXPOSURE, self.exposure)
        self._cap = cap

    @property
    def source_fps(self) -> float:
        """The frame rate the device or file reports (0 if unknown)."""
        if self._cap is None:
            return 0.0
        v = float(self._cap.get(cv2.CAP_PROP_FPS))
        return v if np.isfinite(v) and v > 0 else 0.0

    def read(self) -> Captured | None:
        """The next frame; None at the end of a file; SourceError when a device stops."""
        if self._cap is None:
            raise SourceError("source not open")
        ok, img = self._cap.read()
        stamp = time.time_ns() if self.live else None
        if not ok or img is None:
            if self.live:
                raise SourceError(f"device {self.target!r} delivered no frame (gone?)")
            if self.loop:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = self._cap.read()
                if not ok or img is None:
                    raise SourceError(f"video {self.target!r}: cannot rewind")
            else:
                return None
        frame: NDArray[np.uint8] = np.asarray(img, dtype=np.uint8)
        if self.encoding == "mono8" and frame.ndim == 3:
            frame = np.asarray(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
        return Captured(frame, stamp, "")

    def close(self) -> None:
        """Release the capture."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None
