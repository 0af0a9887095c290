"""Pure parts of the camera service: Frame / CameraInfo messages and the simulated camera.

Nothing here opens a session or a device; ``service.py`` feeds these from Zenoh and from
``sources.py``. The lockstep experiment may use :class:`SimCamera` (or tagvio.render
directly) with a SimClock-driven Truth stream.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from tagvio.camera_model import CameraModel
from tagvio.geometry import quat_to_rot, transform_from_pq
from tagvio.render import Renderer
from tagvio.wire import header

F64 = NDArray[np.float64]


class FrameEncoder:
    """Turns images (gray H x W or BGR H x W x 3, uint8) into tagvio.Frame/1 messages."""

    def __init__(
        self, camera: str, encoding: str = "mono8", jpeg: bool = False, jpeg_quality: int = 90
    ) -> None:
        if encoding not in ("mono8", "bgr8"):
            raise ValueError(f"encoding must be mono8 or bgr8, got {encoding!r}")
        self.camera = camera
        self.encoding = encoding
        self.jpeg = jpeg
        self.jpeg_quality = int(jpeg_quality)

    def pixels(self, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The image converted to this encoder's channel layout (mono8 or bgr8)."""
        if img.ndim == 2 and self.encoding == "bgr8":
            return np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
        if img.ndim == 3 and self.encoding == "mono8":
            return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
        return img

    def encode(
        self, img: NDArray[np.uint8], *, stamp_ns: int, seq: int, source: str, exposure_s: float | None = None
    ) -> dict[str, Any]:
        """A Frame message; stamp_ns = mid-exposure capture time."""
        px = np.ascontiguousarray(self.pixels(img))
        if self.jpeg:
            ok, buf = cv2.imencode(".jpg", px, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ValueError("JPEG encoding failed")
            data, enc = buf.tobytes(), "jpeg"
        else:
            data, enc = px.tobytes(), self.encoding
        msg = {
            **header("tagvio.Frame/1", stamp_ns=stamp_ns, seq=seq, source=source),
            "camera": self.camera,
            "width": int(px.shape[1]),
            "height": int(px.shape[0]),
            "encoding": enc,
        }
        if exposure_s is not None:
            msg["exposure_s"] = float(exposure_s)
        msg["data"] = data  # last: a shared-memory publisher writes it once (wire.encode_parts)
        return msg


def decode_frame(msg: dict[str, Any]) -> NDArray[np.uint8]:
    """Pixels of a Frame message (mono8 -> H x W, bgr8 -> H x W x 3, jpeg -> as stored)."""
    enc = msg["encoding"]
    if enc == "jpeg":
        img = cv2.imdecode(np.frombuffer(msg["data"], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError("undecodable JPEG frame")
        return np.asarray(img, dtype=np.uint8)
    ch = 3 if enc == "bgr8" else 1
    shape = (msg["height"], msg["width"], 3) if ch == 3 else (msg["height"], msg["width"])
    return np.frombuffer(msg["data"], dtype=np.uint8).reshape(shape)


def camera_info_message(
    camera: CameraModel, *, name: str, stamp_ns: int, seq: int, source: str, T_BC: F64 | None = None
) -> dict[str, Any]:
    """A CameraInfo message of ``camera`` published under camera name ``name``."""
    msg = {
        **header("tagvio.CameraInfo/1", stamp_ns=stamp_ns, seq=seq, source=source),
        **camera.to_message_fields(),
        "camera": name,
    }
    if T_BC is not None:
        msg["T_BC"] = [float(v) for v in np.asarray(T_BC, dtype=np.float64).reshape(-1)]
    return msg


def scaled_camera(camera: CameraModel, width: int, height: int) -> CameraModel:
    """``camera`` with K scaled to frames of another size (what resizing the sensor does)."""
    sx, sy = width / camera.width, height / camera.height
    K = camera.K.copy()
    K[0, 0] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5  # OpenCV pixel centres: scale about the image corner
    K[1, 1] *= sy
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return CameraModel(width, height, K, camera.D, camera.model, camera.name)


@dataclass(frozen=True)
class CameraMotion:
    """Camera pose and velocities at one instant (the renderer's inputs)."""

    T_WC: F64
    v_W: F64
    w_C: F64


def camera_motion(truth: dict[str, Any], T_BC: F64) -> CameraMotion:
    """Camera pose T_WC = T_WB · T_BC and velocities from a Truth message (rigid body).

    v_C = v_B + R_WB (w_B x p_BC) in the map frame; w_C = R_CB w_B in the camera frame.
    """
    T_WB = transform_from_pq(truth["p"], truth["q"])
    R_WB = quat_to_rot(truth["q"])
    w_B = np.asarray(truth["w"], dtype=np.float64)
    p_BC = T_BC[:3, 3]
    v_W = np.asarray(truth["v"], dtype=np.float64) + R_WB @ np.cross(w_B, p_BC)
    w_C = T_BC[:3, :3].T @ w_B
    return CameraMotion(T_WB @ T_BC, v_W, w_C)


class FrameSchedule:
    """Which Truth stamps become frames: one per ``1/rate_hz`` of simulated time.

    Frames fall on the grid of multiples of the period; a truth whose stamp reaches the
    next grid point triggers a frame stamped with that truth's own stamp (its pose is the
    mid-exposure pose). A jump over several periods skips frames (counted), never bursts.
    The very first truth makes a frame at once, wherever it falls (a restarted camera
    must not wait for the grid); the grid then resumes at the first grid point at least
    half a period later.
    """

    def __init__(self, rate_hz: float) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.period_ns = round(1e9 / rate_hz)
        self.next_ns: int | None = None
        self.skipped = 0

    def due(self, stamp_ns: int) -> bool:
        """True when a frame should be rendered for a truth stamped ``stamp_ns``."""
        if self.next_ns is None:
            self.next_ns = -(-(stamp_ns + self.period_ns // 2) // self.period_ns) * self.period_ns
            return True
        if stamp_ns < self.next_ns:
            return False
        behind = (stamp_ns - self.next_ns) // self.period_ns
        self.skipped += int(behind)
        self.next_ns += (behind + 1) * self.period_ns
        return True


class DueTruth:
    """The Truth the sim camera renders next: the newest due one (thread-safe).

    Truths arrive on the bus's thread at the simulator's rate (e.g. 100 Hz); the render
    loop takes one whenever it is free. Due-ness is decided here, as each truth arrives,
    so a due truth is never replaced by a later one that is not due: frames stay on the
    schedule's grid even when rendering lags (a due truth replaced by the next due one is
    counted in ``skipped``, as are frames the truth stream itself jumped over). Before
    ``start`` (the renderer is not built yet) the newest truth is kept, whatever its stamp;
    ``start`` makes it the first frame.
    """

    def __init__(self, schedule: FrameSchedule) -> None:
        self.schedule = schedule
        self._lock = threading.Lock()
        self._truth: dict[str, Any] | None = None
        self._started = False
        self._replaced = 0

    def put(self, truth: dict[str, Any]) -> bool:
        """Offer an arriving truth; True when a frame is now waiting to be rendered."""
        with self._lock:
            if self._started:
                if not self.schedule.due(int(truth["stamp_ns"])):
                    return False
                if self._truth is not None:
                    self._replaced += 1
            self._truth = truth
            return self._started

    def start(self) -> bool:
        """From now on only due truths are kept; True when a truth (the first frame) is waiting."""
        with self._lock:
            self._started = True
            if self._truth is None:
                return False
            return self.schedule.due(int(self._truth["stamp_ns"]))

    def take(self) -> dict[str, Any] | None:
        """The truth to render now (None if there is none), removed."""
        with self._lock:
            truth, self._truth = self._truth, None
            return truth if self._started else None

    @property
    def skipped(self) -> int:
        """Frames not rendered: due truths replaced before rendering, plus gaps in the stream."""
        with self._lock:
            return self._replaced + self.schedule.skipped


class SimCamera:
    """The simulated camera: Truth messages in, (image, mid-exposure stamp) out at the frame rate."""

    def __init__(self, renderer: Renderer, T_BC: F64, rate_hz: float) -> None:
        self.renderer = renderer
        self.T_BC = np.asarray(T_BC, dtype=np.float64)
        self.schedule = FrameSchedule(rate_hz)

    def on_truth(self, truth: dict[str, Any]) -> tuple[NDArray[np.uint8], int] | None:
        """Render if this truth is due; returns (image, stamp_ns) or None."""
        if not self.schedule.due(int(truth["stamp_ns"])):
            return None
        return self.frame(truth)

    def frame(self, truth: dict[str, Any]) -> tuple[NDArray[np.uint8], int]:
        """Render this truth whatever its stamp (the caller keeps the schedule): (image, stamp_ns)."""
        m = camera_motion(truth, self.T_BC)
        return self.renderer.render(m.T_WC, v_W=m.v_W, w_C=m.w_C), int(truth["stamp_ns"])


@dataclass(frozen=True)
class Verdict:
    """What the camera does after a source failure or at the end of its input (SourcePolicy).

    ``action``: ``retry`` (after ``delay_s``), ``hold`` (keep serving CameraInfo until
    stopped) or ``exit`` (with ``code``); ``state`` and ``message``: the Health to report now.
    """

    action: Literal["retry", "hold", "exit"]
    state: str
    message: str
    code: int = 0
    delay_s: float = 0.0


@dataclass(frozen=True)
class SourcePolicy:
    """The camera's retry and end-of-input rules, pure so that they are tested without a device.

    Config keys on_failure, max_retries (0 = forever), retry_delay_s and on_end.
    """

    on_failure: Literal["exit", "retry"] = "exit"
    max_retries: int = 0
    retry_delay_s: float = 1.0
    on_end: Literal["exit", "fail", "loop", "hold"] = "exit"

    def failure(self, err: Exception, attempt: int) -> Verdict:
        """The ``attempt``-th consecutive failure (1 = the first): retry, or give up with code 1."""
        if self.on_failure == "retry" and (self.max_retries == 0 or attempt <= self.max_retries):
            return Verdict("retry", "degraded", f"source failed, retrying: {err}", delay_s=self.retry_delay_s)
        return Verdict("exit", "failed", f"source failed: {err}", code=1)

    def end(self, frames: int) -> Verdict:
        """The input ended after ``frames`` frames (``loop`` never ends: the source starts over)."""
        if self.on_end == "hold":
            return Verdict(
                "hold", "degraded", f"end of input after {frames} frames; holding (CameraInfo still served)"
            )
        if self.on_end == "fail":
            return Verdict("exit", "failed", f"end of input after {frames} frames", code=1)
        return Verdict("exit", "stopped", f"end of input after {frames} frames")
