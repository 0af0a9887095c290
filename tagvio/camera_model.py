"""Pinhole camera with lens distortion: calibration files, projection and undistortion.

Two distortion models, the ones ROS ``camera_info`` names and OpenCV implements:
``plumb_bob`` (radial-tangential k1, k2, p1, p2, k3; cv2.projectPoints) and
``equidistant`` (fisheye k1..k4; cv2.fisheye). The renderer distorts with exactly the
function the detector inverts, so synthetic images obey the model they claim.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from tagvio.camera_kernel import undistort_plumb_bob
from tagvio.errors import CameraError

DistortionModel = Literal["plumb_bob", "equidistant"]
MODELS: tuple[str, ...] = ("plumb_bob", "equidistant")
_ALIASES = {"radtan": "plumb_bob", "rational_polynomial": "plumb_bob", "fisheye": "equidistant"}


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics K (3x3), distortion D and image size; the camera frame is OpenCV optical."""

    width: int
    height: int
    K: NDArray[np.float64] = field(repr=False)
    D: NDArray[np.float64] = field(repr=False)
    model: DistortionModel = "plumb_bob"
    name: str = "camera"

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraError(
                f"camera {self.name}: image size must be positive, got {self.width}x{self.height}"
            )
        if self.model not in MODELS:
            raise CameraError(f"camera {self.name}: unknown distortion model {self.model!r}")
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"camera {self.name}: K needs positive finite fx, fy")
        n = 4 if self.model == "equidistant" else 5
        D = np.zeros(n)
        d_in = np.asarray(self.D, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(d_in)):
            raise CameraError(f"camera {self.name}: non-finite distortion coefficients")
        D[: min(n, d_in.size)] = d_in[:n]
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)

    @property
    def fx(self) -> float:
        """Focal length in x (px)."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Focal length in y (px)."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point x (px)."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point y (px)."""
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return bool(np.any(self.D != 0.0))

    def project(self, points_C: ArrayLike) -> NDArray[np.float64]:
        """Pixels (N, 2) of camera-frame points (N, 3) with z > 0, distortion applied."""
        pts = np.asarray(points_C, dtype=np.float64).reshape(-1, 1, 3)
        zero = np.zeros(3)
        if self.model == "equidistant":
            px, _ = cv2.fisheye.projectPoints(pts, zero, zero, self.K, self.D)
        else:
            px, _ = cv2.projectPoints(pts, zero, zero, self.K, self.D)
        return np.asarray(px, dtype=np.float64).reshape(-1, 2)

    def distort_normalized(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Distorted pixels (N, 2) of ideal normalized coordinates (N, 2) = (x/z, y/z).

        plumb_bob is evaluated here in numpy with the operations of OpenCV's projectPoints
        (cvProjectPoints2: the same products and sums in the same order, so the same
        doubles; tests/core/test_camera_model.py checks it bit for bit), at a quarter of
        its instructions for the 636 points multitag's raw-pixel metric asks of a 53-tag
        frame (0.27 M against 1.0 M, callgrind). Like projectPoints it ignores the skew K[0, 1]. equidistant: cv2.fisheye.
        """
        a = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.model == "equidistant":
            return self.project(np.concatenate([a, np.ones((len(a), 1))], axis=1))
        k0, k1, p1, p2, k2 = self.D.tolist()
        x, y = np.ascontiguousarray(a.T)
        with np.errstate(all="ignore"):  # (overflow: NaN out, as from OpenCV, without a warning)
            r2 = x * x + y * y
            r4 = r2 * r2
            r6 = r4 * r2
            a1 = 2.0 * x * y
            cdist = 1.0 + k0 * r2 + k1 * r4 + k2 * r6
            xd = x * cdist + p1 * a1 + p2 * (r2 + 2.0 * x * x)
            yd = y * cdist + p1 * (r2 + 2.0 * y * y) + p2 * a1
            # (OpenCV also divides by 1 + 0 r2 + 0 r4 + 0 r6, adds 0 r2 + 0 r4 and applies the
            # identity tilt: exact, except that a non-finite xd or yd makes both NaN there)
            out = np.empty((len(a), 2))
            out[:, 0] = xd * self.K[0, 0] + self.K[0, 2]
            out[:, 1] = yd * self.K[1, 1] + self.K[1, 2]
        bad = ~(np.isfinite(xd) & np.isfinite(yd))
        if bad.any():
            out[bad] = np.nan
        return out

    def normalize(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Ideal normalized coordinates (N, 2) of distorted pixels (N, 2): distortion undone."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if self.model == "equidistant":
            out = cv2.fisheye.undistortPoints(px, self.K, self.D)
        elif self.has_distortion:
            # cv2.undistortPoints' iteration (40 steps or 1e-10 px), compiled: the same doubles
            return undistort_plumb_bob(
                np.ascontiguousarray(px.reshape(-1, 2)), self.fx, self.fy, self.cx, self.cy, self.D
            )
        else:
            out = (px - self.K[:2, 2]) / np.array([self.fx, self.fy])
            return out.reshape(-1, 2)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def undistort_pixels(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Undistorted pixels (N, 2) in the same K: what an ideal pinhole would have seen."""
        n = self.normalize(pixels)
        return n * np.array([self.fx, self.fy]) + self.K[:2, 2]

    def to_message_fields(self) -> dict[str, Any]:
        """Fields of a CameraInfo message (schema tagvio.CameraInfo/1)."""
        return {
            "camera": self.name,
            "width": self.width,
            "height": self.height,
            "K": [float(v) for v in self.K.reshape(-1)],
            "distortion_model": self.model,
            "D": [float(v) for v in self.D],
        }

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> CameraModel:
        """Rebuild a camera from a decoded CameraInfo message."""
        return cls(
            width=int(msg["width"]),
            height=int(msg["height"]),
            K=np.asarray(msg["K"], dtype=np.float64),
            D=np.asarray(msg["D"], dtype=np.float64),
            model=msg["distortion_model"],
            name=str(msg.get("camera", "camera")),
        )

    @classmethod
    def simple(
        cls,
        width: int,
        height: int,
        fx: float,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        dist: ArrayLike = (),
        model: DistortionModel = "plumb_bob",
        name: str = "camera",
    ) -> CameraModel:
        """A camera from scalar intrinsics (scenario files use this form)."""
        K = np.array(
            [
                [fx, 0.0, width / 2.0 if cx is None else cx],
                [0.0, fx if fy is None else fy, height / 2.0 if cy is None else cy],
                [0.0, 0.0, 1.0],
            ]
        )
        return cls(
            width=width, height=height, K=K, D=np.asarray(dist, dtype=np.float64), model=model, name=name
        )


def _matrix(value: Any, rows: int, cols: int, what: str) -> NDArray[np.float64]:
    data = value.get("data") if isinstance(value, dict) else value
    arr = np.asarray(data, dtype=np.float64).reshape(-1)
    if arr.size != rows * cols:
        raise ValueError(f"{what} needs {rows * cols} numbers, got {arr.size}")
    return arr.reshape(rows, cols)


def parse_camera(doc: Any, source: str = "<memory>") -> CameraModel:
    """A CameraModel from a parsed ROS camera_info YAML (or the OpenCV FileStorage keys)."""
    if not isinstance(doc, dict):
        raise CameraError(f"{source}: a camera file must be a YAML mapping")
    try:
        width = int(doc.get("image_width", doc.get("width")) or 0)
        height = int(doc.get("image_height", doc.get("height")) or 0)
        K = _matrix(doc["camera_matrix"], 3, 3, "camera_matrix")
        model_name = str(doc.get("distortion_model", "plumb_bob"))
        model_name = _ALIASES.get(model_name, model_name)
        dist = doc.get("distortion_coefficients", {"data": []})
        D = np.asarray(dist.get("data") if isinstance(dist, dict) else dist, dtype=np.float64).reshape(-1)
    except KeyError as err:
        raise CameraError(f"{source}: missing key {err.args[0]!r} (expected a ROS camera_info YAML)") from err
    except (TypeError, ValueError, OverflowError, AttributeError) as err:
        raise CameraError(f"{source}: {err}") from err
    if model_name not in MODELS:
        raise CameraError(
            f"{source}: distortion_model {model_name!r} not supported; use {' or '.join(MODELS)}"
        )
    model: DistortionModel = "equidistant" if model_name == "equidistant" else "plumb_bob"
    return CameraModel(
        width=width, height=height, K=K, D=D, model=model, name=str(doc.get("camera_name", "camera"))
    )


def _read_opencv_storage(path: Path) -> dict[str, Any]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        K = fs.getNode("camera_matrix").mat()
        D = fs.getNode("distortion_coefficients").mat()
        if K is None:
            raise CameraError(f"{path}: OpenCV file without camera_matrix")
        model = fs.getNode("distortion_model").string() or "plumb_bob"
        return {
            "image_width": int(fs.getNode("image_width").real()),
            "image_height": int(fs.getNode("image_height").real()),
            "camera_name": fs.getNode("camera_name").string() or path.stem,
            "camera_matrix": K.reshape(-1).tolist(),
            "distortion_model": model,
            "distortion_coefficients": [] if D is None else D.reshape(-1).tolist(),
        }
    finally:
        fs.release()


def load_camera(path: str | Path) -> CameraModel:
    """Load a ROS camera_info YAML or an OpenCV FileStorage YAML (``%YAML:1.0`` header)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as err:
        raise CameraError(f"{p}: cannot read camera file: {err.strerror}") from err
    if text.lstrip().startswith("%YAML:1.0"):
        return parse_camera(_read_opencv_storage(p), str(p))
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise CameraError(f"{p}: not valid YAML: {err}") from err
    return parse_camera(doc, str(p))


def camera_info_doc(camera: CameraModel) -> dict[str, Any]:
    """The ROS camera_info YAML mapping of a camera (what :func:`load_camera` reads back).

    ``projection_matrix`` is K with a zero fourth column and ``rectification_matrix`` the
    identity: a monocular camera, as ROS ``camera_calibration`` writes it.
    """
    K = [float(x) for x in camera.K.reshape(-1)]
    D = [float(x) for x in camera.D.reshape(-1)]
    P = [K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
    return {
        "image_width": int(camera.width),
        "image_height": int(camera.height),
        "camera_name": str(camera.name),
        "camera_matrix": {"rows": 3, "cols": 3, "data": K},
        "distortion_model": str(camera.model),
        "distortion_coefficients": {"rows": 1, "cols": len(D), "data": D},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": P},
    }


def save_camera(camera: CameraModel, path: str | Path, comment: str = "") -> Path:
    """Write the camera as a ROS camera_info YAML (a ``# comment`` line first when given)."""
    p = Path(path)
    head = f"# {comment}\n" if comment else ""
    p.write_text(head + yaml.safe_dump(camera_info_doc(camera), sort_keys=False))
    return p
