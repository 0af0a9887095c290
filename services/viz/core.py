"""The viz logging core: tagvio messages in, Rerun entities out (imports rerun, never zenoh).

One ``log_<stream>()`` per stream, static things logged once, entity paths mirroring the
transform tree, and the layout as one blueprint expression (``default_blueprint``). The same
core runs live (``services/viz/service.py`` feeds it from the bus) and offline.

Offline use (``tagvio experiment --rrd``): write the same view from in-memory messages::

    from services.viz.core import write_rrd

    write_rrd("out/viz.rrd", tag_map, camera, T_BC, messages)

where ``messages`` is an iterable of ``(key, msg)`` or ``(key, msg, recv_ns)`` in arrival
order (keys as in tagvio.keys, msgs decoded tagvio dicts; ``recv_ns`` gives the latency
plots). Or drive a VizLogger yourself::

    rec = rr.RecordingStream("tagvio")
    rec.save(path, default_blueprint=default_blueprint(tag_map))
    viz = VizLogger(rec, tag_map, camera=camera, T_BC=T_BC)
    viz.log_map()
    for key, msg in messages:
        viz.handle(key, msg)
    viz.finish()

Entity tree (all in the map frame W, which is right-handed z-down: see README)::

    world                          ViewCoordinates RIGHT_HAND_Z_DOWN (static)
    world/map/axes                 map axes x, y, z(down)
    world/map/tags                 textured quads (or boxes by size class with id labels)
    world/map/seen                 outlines of the tags detected in the current frame
    world/body                     Transform3D T_WB (from body_source)
    world/body/frame               vehicle box and FRD axes
    world/body/camera              Transform3D T_BC + Pinhole (real K, RDF)
    world/body/camera/image        the camera image (rate-limited)
    world/body/camera/image/tags   detected tag outlines and ids
    world/vo/<name>/candidates     per-tag body positions: inlier green, outlier red + reason
    world/vo/<name>/pose           fused VO position with its covariance ellipsoid
    world/ekf, world/truth, world/setpoint   current positions
    world/trajectories/<source>    line strips of vo/<name>, ekf, truth, setpoint
    plots/position/{x,y,z}/<source>, plots/error/<source>, plots/timing/..., plots/quality/<name>

Timelines: ``capture_time`` (stamp_ns of every message: camera capture time) and
``autopilot_time`` (Odometry.time_usec; Truth.t_sim_ns in simulation).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import ArrayLike, NDArray

from services.viz.config import Config
from tagvio.camera_model import CameraModel
from tagvio.geometry import rot_to_quat
from tagvio.tagfamily import family_info, tag_bitmap
from tagvio.tagmap import TagMap, seed_size_class

__all__ = ["VizLogger", "default_blueprint", "write_rrd"]

CAPTURE = "capture_time"
AUTOPILOT = "autopilot_time"

GREEN = (40, 200, 70)
RED = (235, 30, 30)
COLORS: dict[str, tuple[int, int, int]] = {
    "vo": (255, 170, 0),
    "ekf": (0, 160, 255),
    "truth": (240, 240, 240),
    "setpoint": (200, 80, 255),
}
_VO_EXTRA = [(255, 120, 40), (255, 220, 90), (180, 255, 60), (255, 90, 160)]
SIZE_CLASS_COLORS = {"XL": (220, 60, 60), "L": (230, 150, 40), "M": (70, 180, 90), "S": (70, 120, 230)}


def xyzw(q_wxyz: ArrayLike) -> rr.Quaternion:
    """A Rerun quaternion from a tagvio one."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=np.float64).reshape(4))
    return rr.Quaternion(xyzw=[x, y, z, w])  # tagvio wire is [w, x, y, z]; Rerun wants [x, y, z, w]


def _stamp(rec: rr.RecordingStream, stamp_ns: int) -> None:
    rec.reset_time()  # a timeline set for an earlier message must not leak into this one
    rec.set_time(CAPTURE, timestamp=np.datetime64(int(stamp_ns), "ns"))


@dataclass
class _Track:
    """A bounded trajectory: decimated by 2 whenever it reaches ``max_points``."""

    max_points: int
    points: list[tuple[float, float, float]] = field(default_factory=list)
    stride: int = 1
    _n: int = 0
    last_logged_ns: int = -(2**62)
    dirty: bool = False

    def add(self, p: Sequence[float]) -> None:
        self._n += 1
        if (self._n - 1) % self.stride:
            return
        self.points.append((float(p[0]), float(p[1]), float(p[2])))
        self.dirty = True
        if len(self.points) >= self.max_points:
            self.points = self.points[::2]
            self.stride *= 2


class _TruthBuffer:
    """Recent truth positions for interpolation at another message's stamp."""

    def __init__(self, horizon: int = 512) -> None:
        self._t: deque[int] = deque(maxlen=horizon)
        self._p: deque[NDArray[np.float64]] = deque(maxlen=horizon)

    def add(self, stamp_ns: int, p: Sequence[float]) -> None:
        if self._t and stamp_ns <= self._t[-1]:
            return
        self._t.append(stamp_ns)
        self._p.append(np.asarray(p, dtype=np.float64))

    def at(self, stamp_ns: int, tol_ns: int = 60_000_000) -> NDArray[np.float64] | None:
        """Truth position at ``stamp_ns`` (linear between neighbours; nearest within tol)."""
        if not self._t:
            return None
        t = np.fromiter(self._t, dtype=np.int64)
        i = int(np.searchsorted(t, stamp_ns))
        if 0 < i < len(t):
            t0, t1 = t[i - 1], t[i]
            a = (stamp_ns - t0) / max(1, t1 - t0)
            if t1 - t0 <= 4 * tol_ns:
                return (1 - a) * self._p[i - 1] + a * self._p[i]
        j = min(max(i, 0), len(t) - 1)
        if i > 0 and abs(t[i - 1] - stamp_ns) < abs(t[j] - stamp_ns):
            j = i - 1
        return self._p[j] if abs(int(t[j]) - stamp_ns) <= tol_ns else None


def _tag_atlas(tag_map: TagMap, cell_px: int) -> tuple[NDArray[np.uint8], dict[int, tuple[float, ...]]]:
    """All tag bitmaps of a map in one RGB texture; per id its (u0, v0, u1, v1).

    Each bitmap is upscaled with nearest neighbour (crisp bits under linear filtering) and
    padded by one replicated pixel so neighbouring cells never bleed into each other.
    """
    info = family_info(tag_map.family)
    side = info.total_width * cell_px
    pad = 1
    cell = side + 2 * pad
    ids = tag_map.ids()
    cols = max(1, math.ceil(math.sqrt(len(ids))))
    rows = max(1, math.ceil(len(ids) / cols))
    atlas = np.full((rows * cell, cols * cell), 255, dtype=np.uint8)
    uv: dict[int, tuple[float, ...]] = {}
    H, W = atlas.shape
    for k, tag_id in enumerate(ids):
        r, c = divmod(k, cols)
        big = np.kron(tag_bitmap(tag_map.family, tag_id), np.ones((cell_px, cell_px), dtype=np.uint8))
        atlas[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell] = np.pad(big, pad, mode="edge")
        x0, y0 = c * cell + pad, r * cell + pad
        uv[tag_id] = (x0 / W, y0 / H, (x0 + side) / W, (y0 + side) / H)
    return np.repeat(atlas[:, :, None], 3, axis=2), uv


def tag_quads(
    tag_map: TagMap, cell_px: int = 4
) -> tuple[
    NDArray[np.float32], NDArray[np.uint32], NDArray[np.float32], NDArray[np.float32], NDArray[np.uint8]
]:
    """One quad of the printed tag (with its margin) per tag: vertices, triangles, uv, normals, atlas.

    The quad spans the printed width (tag size x total_width / width_at_border) so that the
    black border of the texture lands exactly on the tag's size. Texture columns run along
    the tag's x (right) and rows along its y (down), as tag_bitmap lays them out, so the tag
    reads unmirrored from above (looking along the tag's +z, into the floor).
    """
    info = family_info(tag_map.family)
    atlas, uv = _tag_atlas(tag_map, cell_px)
    verts, tris, uvs, normals = [], [], [], []
    for k, tag_id in enumerate(tag_map.ids()):
        tag = tag_map.tags[tag_id]
        h = tag.size * info.total_width / info.width_at_border / 2.0
        # tag frame A: x right, y down; corners top-left, top-right, bottom-right, bottom-left
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        verts.extend((tag.T_WA[:3, :3] @ local.T).T + tag.T_WA[:3, 3])
        normals.extend([-tag.T_WA[:3, 2]] * 4)  # the printed face looks along -z_A (out of the floor)
        u0, v0, u1, v1 = uv[tag_id]
        uvs.extend([(u0, v0), (u1, v0), (u1, v1), (u0, v1)])
        b = 4 * k
        tris.extend([(b, b + 1, b + 2), (b, b + 2, b + 3)])
    return (
        np.asarray(verts, dtype=np.float32).reshape(-1, 3),
        np.asarray(tris, dtype=np.uint32).reshape(-1, 3),
        np.asarray(uvs, dtype=np.float32).reshape(-1, 2),
        np.asarray(normals, dtype=np.float32).reshape(-1, 3),
        atlas,
    )


def tag_map_mesh(tag_map: TagMap, cell_px: int = 4) -> rr.Mesh3D:
    """The whole map as one textured mesh (see ``tag_quads``): one entity, one texture."""
    verts, tris, uvs, normals, atlas = tag_quads(tag_map, cell_px)
    return rr.Mesh3D(
        vertex_positions=verts,
        triangle_indices=tris,
        vertex_normals=normals,
        vertex_texcoords=uvs,
        albedo_texture=atlas,
        face_rendering=rr.components.MeshFaceRendering.DoubleSided,
    )


def tag_map_boxes(tag_map: TagMap) -> rr.Boxes3D:
    """The map as flat boxes of the tag size, coloured by seed size class, labelled by id."""
    tags = [tag_map.tags[i] for i in tag_map.ids()]
    return rr.Boxes3D(
        centers=[t.position for t in tags],
        half_sizes=[(t.size / 2, t.size / 2, 0.002) for t in tags],
        quaternions=[xyzw(t.rotation) for t in tags],
        colors=[SIZE_CLASS_COLORS[seed_size_class(t.id)] for t in tags],
        labels=[str(t.id) for t in tags],
        fill_mode="solid",
    )


def ellipsoid_axes(cov36: Sequence[float], sigma: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Half-axes (3,) and rotation [w, x, y, z] of the ``sigma`` ellipsoid of a 6x6 pose covariance.

    Uses the position block (upper-left 3x3): C = R diag(a^2) R^T / sigma^2 with the columns
    of R the eigenvectors (made a proper rotation) and a the half-axes.
    """
    C = np.asarray(cov36, dtype=np.float64).reshape(6, 6)[:3, :3]
    C = 0.5 * (C + C.T)
    vals, vecs = np.linalg.eigh(C)
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    half = sigma * np.sqrt(np.clip(vals, 0.0, None))
    return half, rot_to_quat(vecs)


def cov_ellipsoid(p: Sequence[float], cov36: Sequence[float], sigma: float) -> rr.Ellipsoids3D:
    """The position covariance as a translucent ``sigma``-sigma ellipsoid centred on ``p``."""
    half, q = ellipsoid_axes(cov36, sigma)
    return rr.Ellipsoids3D(
        centers=[p],
        half_sizes=[np.maximum(half, 1e-3)],  # a degenerate covariance still shows as a dot
        quaternions=[xyzw(q)],
        colors=[(*COLORS["vo"], 90)],
        fill_mode="solid",
    )


def default_blueprint(tag_map: TagMap | None = None, camera: CameraModel | None = None) -> rrb.Blueprint:
    """3-D view of the map from above and aside, the camera view, and the plots.

    The time panel follows the newest data (live: the present; a file: its end).
    """
    eye = None
    if tag_map is not None and len(tag_map):
        lo, hi = tag_map.extent()
        c = (lo + hi) / 2.0
        span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
        # above the floor is -z (map frame z points down); look from the -x, -y corner
        eye = rrb.EyeControls3D(
            position=[c[0] - 0.55 * span, c[1] - 0.75 * span, -0.75 * span],
            look_target=[c[0], c[1], 0.0],
            eye_up=[0.0, 0.0, -1.0],
        )
    axis_views = [rrb.TimeSeriesView(name=f"{a} [m]", origin=f"plots/position/{a}") for a in ("x", "y", "z")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="map (z down)", origin="world", eye_controls=eye),
            rrb.Vertical(
                rrb.Spatial2DView(
                    name="camera",
                    origin="world/body/camera",
                    visual_bounds=None
                    if camera is None
                    else rrb.VisualBounds2D(x_range=[0, camera.width], y_range=[0, camera.height]),
                ),
                rrb.Tabs(*axis_views),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="error vs truth [m]", origin="plots/error"),
                    rrb.TimeSeriesView(name="timing [ms]", origin="plots/timing"),
                    rrb.TimeSeriesView(name="quality", origin="plots/quality"),
                ),
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=CAPTURE, play_state="following"),
        collapse_panels=True,
    )


class VizLogger:
    """Turns tagvio messages into Rerun entities on one RecordingStream.

    Not thread-safe: call it from one thread (the time cursor of a RecordingStream is
    per thread). ``handle`` dispatches on the message schema.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        tag_map: TagMap | None,
        *,
        camera: CameraModel | None = None,
        T_BC: ArrayLike | None = None,
        config: Config | None = None,
        vehicle_size_m: float = 0.25,
    ) -> None:
        self.rec = rec
        self.tag_map = tag_map
        self.config = config or Config()
        self.camera = camera
        self.T_BC = None if T_BC is None else np.asarray(T_BC, dtype=np.float64).reshape(4, 4)
        self.vehicle_size_m = vehicle_size_m
        self.tracks: dict[str, _Track] = {}
        self.truth = _TruthBuffer()
        self.counts: dict[str, int] = {}
        self._last_image_ns = -(2**62)
        self._styled: set[str] = set()
        self._vo_names: list[str] = []
        self._body_estimator = self.config.body_estimator
        self._camera_logged = False
        self._pending_overlays: dict[int, list[dict[str, Any]]] = {}

    # -- helpers ------------------------------------------------------------------------

    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    def _color(self, source: str) -> tuple[int, int, int]:
        if source.startswith("vo/"):
            name = source[3:]
            if name not in self._vo_names:
                self._vo_names.append(name)
            i = self._vo_names.index(name)
            return COLORS["vo"] if i == 0 else _VO_EXTRA[(i - 1) % len(_VO_EXTRA)]
        return COLORS.get(source, (200, 200, 200))

    def _scalar(self, path: str, value: float, color: tuple[int, int, int], name: str) -> None:
        if path not in self._styled:
            self._styled.add(path)
            self.rec.log(path, rr.SeriesLines(colors=[color], names=[name]), static=True)
        self.rec.log(path, rr.Scalars([float(value)]))

    def _position_series(self, source: str, p: Sequence[float]) -> None:
        label = source.replace("/", "_")
        color = self._color(source)
        for axis, v in zip(("x", "y", "z"), p, strict=True):
            self._scalar(f"plots/position/{axis}/{label}", v, color, source)

    def _track(self, source: str, p: Sequence[float], stamp_ns: int) -> None:
        tr = self.tracks.get(source)
        if tr is None:
            tr = self.tracks[source] = _Track(self.config.trajectory_max_points)
        tr.add(p)
        if stamp_ns - tr.last_logged_ns >= 1e9 / self.config.trajectory_rate_hz:
            self._log_track(source, tr)
            tr.last_logged_ns = stamp_ns

    def _log_track(self, source: str, tr: _Track) -> None:
        if len(tr.points) < 2 or not tr.dirty:
            return
        radius = 0.006 if source != "truth" else 0.004
        self.rec.log(
            f"world/trajectories/{source}",
            rr.LineStrips3D([tr.points], colors=[self._color(source)], radii=[radius], labels=[source]),
        )
        tr.dirty = False

    def _error(self, source: str, stamp_ns: int, p: Sequence[float]) -> None:
        t = self.truth.at(stamp_ns)
        if t is None:
            return
        err = float(np.linalg.norm(np.asarray(p, dtype=np.float64) - t))
        self._scalar(f"plots/error/{source.replace('/', '_')}", err, self._color(source), source)

    def _body(self, p: Sequence[float], q: Sequence[float]) -> None:
        self.rec.log("world/body", rr.Transform3D(translation=p, quaternion=xyzw(q)))

    # -- static -------------------------------------------------------------------------

    def log_map(self) -> None:
        """Static: world view coordinates, map axes, the tags, the body's look, the camera."""
        rec = self.rec
        # The map frame is right-handed z-down (z into the floor): tell the viewer so that
        # "up" on screen is -z and the floor is seen from above (README: view coordinates).
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        rec.log(
            "world/map/axes",
            rr.Arrows3D(
                vectors=[[0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5]],
                colors=[(230, 40, 40), (40, 200, 40), (40, 90, 240)],
                labels=["x", "y", "z (down)"],
                radii=[0.01],
            ),
            static=True,
        )
        if self.tag_map is not None and len(self.tag_map):
            if self.config.textures:
                rec.log("world/map/tags", tag_map_mesh(self.tag_map, self.config.texture_px), static=True)
            else:
                rec.log("world/map/tags", tag_map_boxes(self.tag_map), static=True)
        s = self.vehicle_size_m
        rec.log(
            "world/body/frame",
            rr.Boxes3D(half_sizes=[[s / 2, s / 2, 0.03]], colors=[COLORS["vo"]], radii=[0.004]),
            rr.Arrows3D(
                vectors=[[0.15, 0, 0], [0, 0.15, 0], [0, 0, 0.15]],
                colors=[(230, 40, 40), (40, 200, 40), (40, 90, 240)],
                radii=[0.006],
            ),
            static=True,
        )
        if self.T_BC is not None:
            R = self.T_BC[:3, :3]
            rec.log(
                "world/body/camera",
                rr.Transform3D(translation=self.T_BC[:3, 3], quaternion=xyzw(rot_to_quat(R))),
                static=True,
            )
        if self.camera is not None:
            self._log_pinhole(self.camera)

    def _log_pinhole(self, cam: CameraModel) -> None:
        K = cam.K.copy()
        # tagvio K is OpenCV's (pixel (0, 0) = centre of the top-left pixel); Rerun's image
        # space has (0, 0) at the top-left pixel's corner: shift the principal point by 0.5
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        self.rec.log(
            "world/body/camera",
            rr.Pinhole(
                image_from_camera=K,
                resolution=[cam.width, cam.height],
                camera_xyz=rr.ViewCoordinates.RDF,  # OpenCV optical frame: x right, y down, z forward
                image_plane_distance=0.25,
            ),
            static=True,
        )
        self._camera_logged = True

    def relog_static(self) -> None:
        """Log every static thing again (a new .rrd segment starts without them)."""
        self._styled.clear()
        self.log_map()
        for tr in self.tracks.values():
            tr.dirty = True
            tr.last_logged_ns = -(2**62)

    # -- per message --------------------------------------------------------------------

    def handle(self, key: str, msg: dict[str, Any], recv_ns: int | None = None) -> bool:
        """Log one decoded message; returns False for messages this view ignores."""
        schema = msg.get("schema", "")
        if schema == "tagvio.Frame/1":
            return self.log_frame(msg)
        if schema == "tagvio.VisionPose/1":
            name = key.rsplit("/", 1)[-1] if "/vo/" in key else str(msg.get("estimator", "main"))
            if self.config.estimators and name not in self.config.estimators:
                return False
            self.log_vision_pose(msg, name=name, recv_ns=recv_ns)
        elif schema == "tagvio.Detections/1":
            self.log_detections(msg)
        elif schema == "tagvio.Odometry/1":
            self.log_ekf(msg)
        elif schema == "tagvio.Truth/1":
            self.log_truth(msg)
        elif schema == "tagvio.Setpoint/1":
            self.log_setpoint(msg)
        elif schema == "tagvio.CameraInfo/1":
            self.log_camera_info(msg)
        else:
            return False
        return True

    def log_camera_info(self, msg: dict[str, Any]) -> None:
        """Pinhole from CameraInfo (and T_BC if it carries one); logged again only on change."""
        cam = CameraModel.from_message(msg)
        T_BC = msg.get("T_BC")
        if T_BC is not None:
            T = np.asarray(T_BC, dtype=np.float64).reshape(4, 4)
            if self.T_BC is None or not np.allclose(T, self.T_BC):
                self.T_BC = T
                self.rec.log(
                    "world/body/camera",
                    rr.Transform3D(translation=T[:3, 3], quaternion=xyzw(rot_to_quat(T[:3, :3]))),
                    static=True,
                )
        same = (
            self.camera is not None
            and self._camera_logged
            and (self.camera.width, self.camera.height) == (cam.width, cam.height)
            and np.allclose(self.camera.K, cam.K)
        )
        if not same:
            self.camera = cam
            self._log_pinhole(cam)
        self._count("camera_info")

    def log_frame(self, msg: dict[str, Any]) -> bool:
        """The image, at most ``image_rate_hz`` by capture time; False if skipped."""
        cfg = self.config
        stamp = int(msg["stamp_ns"])
        # 10 % slack: a live poller at exactly the rate must not skip every other frame
        if (
            not cfg.images
            or cfg.image_rate_hz <= 0
            or stamp - self._last_image_ns < 0.9e9 / cfg.image_rate_hz
        ):
            self._count("frames_skipped")
            return False
        w, h, enc, data = msg["width"], msg["height"], msg["encoding"], msg["data"]
        _stamp(self.rec, stamp)
        if enc == "jpeg":
            image: Any = rr.EncodedImage(contents=bytes(data), media_type="image/jpeg")
        else:
            ch = 3 if enc == "bgr8" else 1
            arr = np.frombuffer(data, dtype=np.uint8, count=w * h * ch).reshape(
                (h, w, ch) if ch == 3 else (h, w)
            )
            if cfg.image_jpeg_quality:
                ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, cfg.image_jpeg_quality])
                if not ok:  # pragma: no cover - cv2 encodes any uint8 image
                    return False
                image = rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")
            else:
                image = rr.Image(arr, color_model="BGR" if ch == 3 else "L")
        self.rec.log("world/body/camera/image", image)
        self._last_image_ns = stamp
        tags = self._pending_overlays.pop(stamp, None)
        # the outlines of this very frame, or none (older ones would be shifted on this image)
        if tags is not None:
            self._log_overlay(tags)
        else:
            self.rec.log("world/body/camera/image/tags", rr.Clear(recursive=False))
        self._count("frames_logged")
        return True

    def _log_overlay(self, tags: list[dict[str, Any]]) -> None:
        # tagvio pixels are OpenCV's (centre of the top-left pixel = 0, 0); Rerun's are +0.5
        strips = [np.asarray(t["corners_px"] + t["corners_px"][:1], dtype=np.float32) + 0.5 for t in tags]
        self.rec.log(
            "world/body/camera/image/tags",
            rr.LineStrips2D(strips, labels=[str(t["id"]) for t in tags], colors=[(255, 230, 0)], radii=[1.5]),
        )

    def log_detections(self, msg: dict[str, Any]) -> None:
        """Tag outlines and ids on the image; the detected tags outlined on the map.

        The 2-D outlines are drawn only on the image they were detected in: images are
        rate-limited, so detections of a frame that was not logged would sit on an older
        image, shifted. They are logged with the image (whichever of the two comes second).
        """
        stamp = int(msg["stamp_ns"])
        _stamp(self.rec, stamp)
        tags = msg["tags"]
        if stamp == self._last_image_ns:
            self._log_overlay(tags)
        else:
            self._pending_overlays[stamp] = tags
            while len(self._pending_overlays) > 8:
                self._pending_overlays.pop(next(iter(self._pending_overlays)))
        if self.tag_map is not None:
            seen = [self.tag_map.get(int(t["id"])) for t in tags]
            outlines = [
                np.vstack([tg.corners_world(), tg.corners_world()[:1]]) for tg in seen if tg is not None
            ]
            self.rec.log("world/map/seen", rr.LineStrips3D(outlines, colors=[(255, 230, 0)], radii=[0.006]))
        self._scalar("plots/timing/detector_ms", float(msg["detector_ms"]), (255, 230, 0), "detector_ms")
        self._scalar("plots/quality/n_detected", float(len(tags)), (255, 230, 0), "tags detected")
        self._count("detections")

    def log_vision_pose(self, msg: dict[str, Any], *, name: str = "main", recv_ns: int | None = None) -> None:
        """Candidates (inlier green, outlier red + reason), fused pose + ellipsoid, body, plots."""
        stamp = int(msg["stamp_ns"])
        _stamp(self.rec, stamp)
        src = f"vo/{name}"
        color = self._color(src)
        base = f"world/vo/{name}"
        cands = msg["candidates"]
        if cands:
            self.rec.log(
                f"{base}/candidates",
                rr.Points3D(
                    [c["p"] for c in cands],
                    colors=[GREEN if c["inlier"] else RED for c in cands],
                    radii=[0.015 if c["inlier"] else 0.03 for c in cands],
                    labels=[str(c["id"]) if c["inlier"] else f"{c['id']}: {c['reason']}" for c in cands],
                    show_labels=True,
                ),
            )
        else:
            self.rec.log(f"{base}/candidates", rr.Clear(recursive=False))
        self._scalar(f"plots/timing/compute_ms/{name}", float(msg["compute_ms"]), color, f"{name} compute")
        if recv_ns is not None:
            self._scalar(f"plots/timing/latency_ms/{name}", (recv_ns - stamp) / 1e6, color, f"{name} latency")
        self._scalar(f"plots/quality/{name}", float(msg["quality"]), color, f"{name} quality")
        self._scalar(f"plots/quality/n_used/{name}", float(msg["n_used"]), color, f"{name} tags used")
        if not msg["valid"]:
            self.rec.log(f"{base}/pose", rr.Clear(recursive=False))
            self._count("vo_invalid")
            return
        p, q = msg["p"], msg["q"]
        self.rec.log(f"{base}/pose", cov_ellipsoid(p, msg["cov"], self.config.cov_sigma))
        if not self._body_estimator:
            self._body_estimator = name
        if self.config.body_source == "vo" and name == self._body_estimator:
            self._body(p, q)
        self._track(src, p, stamp)
        self._position_series(src, p)
        self._error(src, stamp, p)
        self._count("vision_pose")

    def log_ekf(self, msg: dict[str, Any]) -> None:
        """The autopilot's estimate: position, trajectory, plots; on both timelines."""
        stamp = int(msg["stamp_ns"])
        _stamp(self.rec, stamp)
        self.rec.set_time(AUTOPILOT, duration=int(msg["time_usec"]) * 1e-6)
        p = msg["p"]
        self.rec.log("world/ekf", rr.Points3D([p], colors=[COLORS["ekf"]], radii=[0.02]))
        if self.config.body_source == "ekf":
            self._body(p, msg["q"])
        self._track("ekf", p, stamp)
        self._position_series("ekf", p)
        self._error("ekf", stamp, p)
        self._count("ekf")

    def log_truth(self, msg: dict[str, Any]) -> None:
        """Simulator ground truth: position, trajectory, plots (and the error reference)."""
        stamp = int(msg["stamp_ns"])
        _stamp(self.rec, stamp)
        if msg.get("t_sim_ns") is not None:
            self.rec.set_time(AUTOPILOT, duration=int(msg["t_sim_ns"]) * 1e-9)
        p = msg["p"]
        self.truth.add(stamp, p)
        self.rec.log("world/truth", rr.Points3D([p], colors=[COLORS["truth"]], radii=[0.015]))
        if self.config.body_source == "truth":
            self._body(p, msg["q"])
        self._track("truth", p, stamp)
        self._position_series("truth", p)
        self._count("truth")

    def log_setpoint(self, msg: dict[str, Any]) -> None:
        """The offboard reference: position, trajectory, plots."""
        stamp = int(msg["stamp_ns"])
        _stamp(self.rec, stamp)
        p = msg["p"]
        self.rec.log(
            "world/setpoint", rr.Points3D([p], colors=[COLORS["setpoint"]], radii=[0.02], labels=["setpoint"])
        )
        self._track("setpoint", p, stamp)
        self._position_series("setpoint", p)
        self._count("setpoint")

    def finish(self) -> None:
        """Log the last state of every trajectory (call at the end of an offline run)."""
        for source, tr in self.tracks.items():
            self._log_track(source, tr)


def write_rrd(
    path: str | Path,
    tag_map: TagMap | None,
    camera: CameraModel | None,
    T_BC: ArrayLike | None,
    messages: Iterable[tuple[str, dict[str, Any]] | tuple[str, dict[str, Any], int]],
    *,
    config: Config | None = None,
    vehicle_size_m: float = 0.25,
    application_id: str = "tagvio",
) -> dict[str, int]:
    """Write the viz view of in-memory messages to an .rrd file (offline runs, experiments).

    Args:
        path: the .rrd to write (parent folders are created).
        tag_map: the map shown (None: no tags).
        camera: the camera model for the frustum (None: taken from a CameraInfo message).
        T_BC: 4x4 camera pose in the body frame (None: from CameraInfo.T_BC if any).
        messages: ``(key, msg)`` or ``(key, msg, recv_ns)`` in arrival order.
        config: view settings (images, rates, textures); defaults otherwise.
        vehicle_size_m: edge of the body box drawn.
        application_id: Rerun application id of the recording.

    Returns:
        Counts of what was logged per stream (``vision_pose``, ``frames_logged``, ...).
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    # offline nothing waits for the data: big batches make few, large chunks (a file that
    # loads fast in the viewer)
    batcher = rr.ChunkBatcherConfig(flush_tick=30.0, flush_num_bytes=32 * 1024 * 1024)
    rec = rr.RecordingStream(application_id, batcher_config=batcher)
    if camera is None:  # the camera view's bounds come from the first CameraInfo, if any
        messages = list(messages)
        infos = [m[1] for m in messages if m[1].get("schema") == "tagvio.CameraInfo/1"]
        cam_for_view = CameraModel.from_message(infos[0]) if infos else None
    else:
        cam_for_view = camera
    rec.save(out, default_blueprint=default_blueprint(tag_map, cam_for_view))
    viz = VizLogger(rec, tag_map, camera=camera, T_BC=T_BC, config=config, vehicle_size_m=vehicle_size_m)
    viz.log_map()
    for item in messages:
        key, msg = item[0], item[1]
        recv_ns = item[2] if len(item) > 2 else None  # type: ignore[misc]
        viz.handle(key, msg, recv_ns)
    viz.finish()
    rec.flush()
    rec.disconnect()
    return dict(viz.counts)
