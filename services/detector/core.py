"""Detector core: AprilTag 3 detection (pupil-apriltags' libapriltag) plus both IPPE poses per tag.

Pure: no Zenoh, no clock reads except ``time.perf_counter`` for the reported ``detector_ms``.
The same object runs in the live service and in lockstep experiments::

    core = DetectorCore(config, tag_map, camera)
    msg = core.detect(gray, stamp_ns=frame["stamp_ns"], seq=1, frame_seq=frame["seq"], camera_name="down")
    # msg is a tagvio.Detections/1 dict, ready for wire.encode

Pipeline per frame (one C call, then a handful of numpy calls for ALL tags at once):

1. ``apriltag_detector_detect`` on the grey image through ctypes (:class:`LibDetector`: the
   same library and detector struct pupil-apriltags builds), its detection structs read in
   one compiled pass (:mod:`tagvio.apriltag_kernel`) instead of pupil's per-detection Python
   objects, so the core costs about what a bare ``pupil_apriltags.Detector.detect`` costs.
2. Pixel convention: the C library reports coordinates 0.5 px larger than OpenCV's (its
   pixel centres are at +0.5). Every pixel this core returns is OpenCV-convention: the
   centre of the top-left pixel is (0, 0); 0.5 is subtracted here, once.
3. Ids absent from the map are dropped and listed in ``unknown_ids``; detections with
   ``decision_margin < min_decision_margin`` are dropped (counted, not listed).
4. Corners undistorted with the camera model (plumb_bob or equidistant) into the same K
   (the raw corners are kept), then both IPPE poses per tag, refined, best first, with their
   ambiguity ratio: :mod:`tagvio.tagpose`, the one tag-pose module every path shares.
"""

from __future__ import annotations

import contextlib
import ctypes
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from services.detector.config import Config
from services.detector.libapriltag import CDetector, DetectorKnobs, ZArray
from tagvio.apriltag_c import ImageU8
from tagvio.apriltag_kernel import read_detections
from tagvio.camera_model import CameraModel
from tagvio.errors import TagvioError
from tagvio.tagfamily import DEFAULT_FAMILY, FAMILIES
from tagvio.tagmap import TagMap
from tagvio.tagpose import tag_poses, undistort_corners

__all__ = [
    "PIXEL_OFFSET",
    "DetectorCore",
    "DetectorStats",
    "FrameError",
    "LibDetector",
    "RawDetections",
    "frame_to_gray",
    "make_detector",
]

PIXEL_OFFSET = 0.5
"""C library pixel coordinate minus OpenCV pixel coordinate of the same point."""

F64 = NDArray[np.float64]


class FrameError(TagvioError):
    """A Frame message whose pixels cannot be turned into a grey image."""


def frame_to_gray(frame: dict[str, Any]) -> NDArray[np.uint8]:
    """The grey uint8 image of a validated tagvio.Frame/1 message (mono8, bgr8 or JPEG).

    mono8 is a zero-copy view of the message bytes. Raises FrameError for a JPEG that does
    not decode or whose size differs from the declared width x height.
    """
    enc = frame["encoding"]
    w, h = int(frame["width"]), int(frame["height"])
    data = frame["data"]
    buf = np.frombuffer(data, dtype=np.uint8)
    if enc == "mono8":
        return buf.reshape(h, w)
    if enc == "bgr8":
        return cv2.cvtColor(buf.reshape(h, w, 3), cv2.COLOR_BGR2GRAY)
    if enc == "jpeg":
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
        if img is None:
            raise FrameError(f"JPEG frame of {buf.size} bytes does not decode")
        if img.shape != (h, w):
            raise FrameError(f"JPEG decodes to {img.shape[1]}x{img.shape[0]}, frame says {w}x{h}")
        return img
    raise FrameError(f"unsupported encoding {enc!r}")


class RawDetections(NamedTuple):
    """Detections of one image straight from the library, pixel coordinates OpenCV-convention."""

    ids: NDArray[np.int64]
    """(N,) tag ids."""
    hamming: NDArray[np.int64]
    """(N,) corrected bit errors."""
    decision_margin: NDArray[np.float64]
    """(N,) decode quality (higher is better)."""
    centers: F64
    """(N, 2) tag centre, px."""
    corners: F64
    """(N, 4, 2) corners in det->p order, px."""


def _empty_raw() -> RawDetections:
    return RawDetections(
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 4, 2))
    )


class LibDetector:
    """One AprilTag 3 detector from the libapriltag that pupil-apriltags bundles, lean ctypes loop.

    Built directly on the C API (``apriltag_detector_create``, ``<family>_create``,
    ``apriltag_detector_add_family_bits``) instead of through ``pupil_apriltags.Detector``,
    because that wrapper (1.0.4) (a) casts ``decode_sharpening`` to int (the upstream default
    0.25 becomes 0), (b) always corrects 2 bits (no ``max_hamming``), (c) frees the family
    before the detector in ``__del__`` (a use-after-free that segfaults now and then), and
    (d) builds one Python object per detection. Here the knobs are set as the C library
    declares them, and all detections are read in one pass.

    ``built`` is a :class:`~services.detector.libapriltag.CDetector` already built for this family
    and ``max_hamming`` (the service builds it in a thread during start-up), taken over by
    this instance; None builds one here (~0.24 s for tagStandard41h12, max_hamming 2).

    Not thread-safe: one instance per thread. ``close()`` (or garbage collection) frees it.
    """

    def __init__(
        self,
        family: str = DEFAULT_FAMILY,
        *,
        nthreads: int = 1,
        quad_decimate: float = 2.0,
        quad_sigma: float = 0.0,
        refine_edges: bool = True,
        decode_sharpening: float = 0.25,
        max_hamming: int = 2,
        built: CDetector | None = None,
    ) -> None:
        if family not in FAMILIES:
            raise ValueError(f"unknown tag family {family!r}; expected one of {', '.join(FAMILIES)}")
        c = CDetector(family, max_hamming) if built is None else built
        if (c.family, c.max_hamming) != (family, int(max_hamming)):
            raise ValueError(
                f"C detector built for {c.family} max_hamming {c.max_hamming}, wanted {family} {max_hamming}"
            )
        if c.detector is None:
            raise ValueError("C detector already closed")
        self.family = family
        self._c = c
        lib = c.lib
        self._lib = lib
        self._ptr: Any = ctypes.cast(c.detector, ctypes.POINTER(DetectorKnobs))
        d = self._ptr.contents
        d.nthreads = int(nthreads)
        d.quad_decimate = float(quad_decimate)
        d.quad_sigma = float(quad_sigma)
        d.refine_edges = int(bool(refine_edges))
        d.decode_sharpening = float(decode_sharpening)
        d.debug = 0
        self._detect = lib.apriltag_detector_detect
        self._detect.restype = ctypes.POINTER(ZArray)
        self._destroy = lib.apriltag_detections_destroy
        self._destroy.restype = None
        lib.image_u8_create.restype = ctypes.POINTER(ImageU8)
        lib.image_u8_destroy.restype = None
        self._img: Any = None
        self._buf: NDArray[np.uint8] | None = None
        self._size = (0, 0)

    @property
    def settings(self) -> dict[str, Any]:
        """The knobs as the C detector holds them (read back from its struct)."""
        d = self._ptr.contents
        return {
            "nthreads": d.nthreads,
            "quad_decimate": d.quad_decimate,
            "quad_sigma": d.quad_sigma,
            "refine_edges": bool(d.refine_edges),
            "decode_sharpening": d.decode_sharpening,
        }

    def _image(self, width: int, height: int) -> NDArray[np.uint8]:
        """The C image buffer for this size, reused across frames of the same size."""
        if self._size != (width, height) or self._buf is None:
            self._free_image()
            img = self._lib.image_u8_create(width, height)
            stride = int(img.contents.stride)
            arr_t = ctypes.c_uint8 * (stride * height)
            raw = arr_t.from_address(ctypes.addressof(img.contents.buf.contents))
            self._buf = np.ctypeslib.as_array(raw).reshape(height, stride)
            self._img = img
            self._size = (width, height)
        return self._buf

    def _free_image(self) -> None:
        if self._img is not None:
            self._lib.image_u8_destroy(self._img)
            self._img = None
            self._buf = None
            self._size = (0, 0)

    def close(self) -> None:
        """Free the image buffer, then the detector, then the family (idempotent)."""
        self._free_image()
        self._ptr = None
        self._c.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: the library may be gone
            self.close()

    @contextlib.contextmanager
    def zarray(self, gray: NDArray[np.uint8]) -> Iterator[ZArray]:
        """The library's zarray of the detections in a 2-D uint8 image, destroyed on exit.

        Raw C results (library pixel convention); :meth:`detect` reads them into arrays.
        """
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a 2-D uint8 image, got {gray.dtype} of shape {gray.shape}")
        if self._ptr is None:
            raise ValueError("detect() after close()")
        h, w = gray.shape
        buf = self._image(w, h)
        buf[:, :w] = gray
        za = self._detect(self._ptr, self._img)
        try:
            yield za.contents
        finally:
            self._destroy(za)

    def detect(self, gray: NDArray[np.uint8]) -> RawDetections:
        """Detect tags in a 2-D uint8 image; coordinates OpenCV-convention (library - 0.5)."""
        with self.zarray(gray) as za:
            n = int(za.size)
            if n == 0:
                return _empty_raw()
            return RawDetections(*read_detections(za.data, n, PIXEL_OFFSET))


def make_detector(config: Config, family: str, built: CDetector | None = None) -> LibDetector:
    """A LibDetector with the knobs of ``config`` (on ``built``, a C detector made beforehand, if given)."""
    return LibDetector(
        family,
        nthreads=config.nthreads,
        quad_decimate=config.quad_decimate,
        quad_sigma=config.quad_sigma,
        refine_edges=config.refine_edges,
        decode_sharpening=config.decode_sharpening,
        max_hamming=config.max_hamming,
        built=built,
    )


@dataclass
class DetectorStats:
    """Running counters of one core (the service mirrors them into Health)."""

    frames: int = 0
    tags: int = 0
    unknown_ids: int = 0
    low_margin: int = 0
    pose_failed: int = 0
    undistort_failed: int = 0
    camera_size_mismatch: int = 0
    by_id_unknown: dict[int, int] = field(default_factory=dict)


class DetectorCore:
    """Frames in, tagvio.Detections/1 dicts out; see the module docstring for the pipeline.

    Stable API (the lockstep experiment calls it directly):

    - ``DetectorCore(config, tag_map=None, camera=None, *, source="detector", built=None)``
    - ``detect(image, *, stamp_ns, seq=0, frame_seq=None, camera_name=None) -> dict``
    - ``set_camera(camera)`` / ``set_map(tag_map)`` between frames
    - ``family``, ``stats`` (:class:`DetectorStats`)

    Without a map every id is kept and sized ``config.tag_size`` (0 = no poses); without a
    camera (or when the image size differs from the camera's) the undistorted corners equal
    the raw ones and no poses are computed: a pose is never made from a wrong calibration.
    ``built``: the C detector of ``config.family_for(tag_map)`` made beforehand (the service
    builds it in a thread while it starts); None builds it here.
    """

    def __init__(
        self,
        config: Config | None = None,
        tag_map: TagMap | None = None,
        camera: CameraModel | None = None,
        *,
        source: str = "detector",
        built: CDetector | None = None,
    ) -> None:
        self.config = config or Config()
        self.family = self.config.family_for(tag_map)
        self.source = source
        self.stats = DetectorStats()
        self._lib = make_detector(self.config, self.family, built)
        self.tag_map: TagMap | None = None
        self._sizes: dict[int, float] = {}
        self.set_map(tag_map)
        self.camera: CameraModel | None = None
        self.set_camera(camera)

    def set_map(self, tag_map: TagMap | None) -> None:
        """Use this map from the next frame on (ids outside it are dropped; sizes from it)."""
        self.tag_map = tag_map
        self._sizes = {} if tag_map is None else {t.id: t.size for t in tag_map}

    def set_camera(self, camera: CameraModel | None) -> None:
        """Use this calibration from the next frame on (None: no undistortion, no poses)."""
        self.camera = camera

    def close(self) -> None:
        """Free the C detector now (also done when the core is garbage-collected)."""
        self._lib.close()

    def detect_raw(self, image: NDArray[np.uint8]) -> RawDetections:
        """The library's detections (OpenCV-convention pixels), no map filter, no poses."""
        return self._lib.detect(image)

    def detect(
        self,
        image: NDArray[np.uint8],
        *,
        stamp_ns: int,
        seq: int = 0,
        frame_seq: int | None = None,
        camera_name: str | None = None,
    ) -> dict[str, Any]:
        """Detect tags in a grey uint8 image and return a tagvio.Detections/1 message.

        Args:
            image: (H, W) uint8 grey image.
            stamp_ns: capture time of the frame (copied to the message).
            seq: sequence number of this Detections message.
            frame_seq: the Frame's seq, if any.
            camera_name: camera of the frame (default: the camera model's name, or "camera").

        Returns:
            The message dict; tags sorted by id; ``unknown_ids`` = decoded ids not in the map.
        """
        t0 = time.perf_counter()
        raw = self._lib.detect(image)
        h, w = image.shape[:2]
        return self.assemble(
            raw,
            width=w,
            height=h,
            stamp_ns=stamp_ns,
            seq=seq,
            frame_seq=frame_seq,
            camera_name=camera_name,
            t0=t0,
        )

    def assemble(
        self,
        raw: RawDetections,
        *,
        width: int,
        height: int,
        stamp_ns: int,
        seq: int = 0,
        frame_seq: int | None = None,
        camera_name: str | None = None,
        t0: float | None = None,
    ) -> dict[str, Any]:
        """The Detections message of library detections ``raw`` (map filter, undistortion, poses).

        ``detect`` = the library call + this; exposed so that detections from elsewhere
        (a recording, a test) go through the same path. ``t0`` (perf_counter) starts the
        ``detector_ms`` clock (default: now).
        """
        if t0 is None:
            t0 = time.perf_counter()
        raw, sizes, unknown = self._select(raw)
        undist, poses = self._poses(raw, sizes, width, height)
        tags = self._tag_entries(raw, undist, sizes, poses)
        self._count(len(tags), unknown)
        msg: dict[str, Any] = {
            "schema": "tagvio.Detections/1",
            "stamp_ns": int(stamp_ns),
            "seq": int(seq),
            "source": self.source,
            "camera": camera_name or (self.camera.name if self.camera is not None else "camera"),
            "family": self.family,
            "tags": tags,
            "width": int(width),
            "height": int(height),
            "unknown_ids": sorted(unknown),
        }
        if frame_seq is not None:
            msg["frame_seq"] = int(frame_seq)
        msg["detector_ms"] = (time.perf_counter() - t0) * 1e3
        return msg

    def _select(self, raw: RawDetections) -> tuple[RawDetections, F64, list[int]]:
        """(the detections kept, ids ascending; their sizes, m; the decoded ids not in the map).

        Without a map every id is kept at ``config.tag_size``; detections below
        ``min_decision_margin`` are dropped and counted (``low_margin``).
        """
        cfg = self.config
        ids = raw.ids
        n_all = len(ids)
        unknown: list[int] = []
        keep = np.ones(n_all, dtype=bool)
        sizes = np.full(n_all, cfg.tag_size)
        if n_all and self.tag_map is not None:
            get = self._sizes.get
            for i, tid in enumerate(ids.tolist()):
                s = get(tid)
                if s is None:
                    keep[i] = False
                    unknown.append(tid)
                else:
                    sizes[i] = s
        if n_all and cfg.min_decision_margin > 0.0:
            low = raw.decision_margin < cfg.min_decision_margin
            self.stats.low_margin += int(np.count_nonzero(low & keep))
            keep &= ~low
        if not keep.all():
            raw = RawDetections(*(a[keep] for a in raw))
            sizes = sizes[keep]
        order = np.argsort(raw.ids, kind="stable")
        if len(order) > 1 and np.any(order != np.arange(len(order))):
            raw = RawDetections(*(a[order] for a in raw))
            sizes = sizes[order]
        return raw, sizes, unknown

    def _poses(
        self, raw: RawDetections, sizes: F64, w: int, h: int
    ) -> tuple[F64, list[tuple[list[dict[str, Any]], float] | None]]:
        """(undistorted corners, per tag its poses and ambiguity or None).

        No camera, or a camera of another image size (counted): the raw corners and no poses.
        """
        n = len(raw.ids)
        cam = self.camera
        if cam is not None and (cam.width, cam.height) != (w, h):
            self.stats.camera_size_mismatch += 1
            cam = None
        undist = raw.corners
        poses: list[tuple[list[dict[str, Any]], float] | None] = [None] * n
        if n and cam is not None:
            xn, undist, bad = undistort_corners(cam, raw.corners)
            self.stats.undistort_failed += int(bad.sum())
            if self.config.poses:
                cfg = self.config
                res = tag_poses(
                    xn,
                    undist,
                    sizes,
                    (sizes > 0.0) & ~bad,
                    cam.K,
                    refine_iters=cfg.refine_iters,
                    ambiguity_floor_px=cfg.ambiguity_floor_px,
                )
                poses = res.poses
                self.stats.pose_failed += res.failed
        return undist, poses

    def _tag_entries(
        self,
        raw: RawDetections,
        undist: F64,
        sizes: F64,
        poses: list[tuple[list[dict[str, Any]], float] | None],
    ) -> list[dict[str, Any]]:
        """The ``tags`` list of the message (plain lists: one conversion per array, one zip over them)."""
        fam = self.family
        tags = []
        for tid, ham, dm, cen, cor, und, size, entry in zip(
            raw.ids.tolist(),
            raw.hamming.tolist(),
            raw.decision_margin.tolist(),
            raw.centers.tolist(),
            raw.corners.tolist(),
            undist.tolist(),
            sizes.tolist(),
            poses,
            strict=True,
        ):
            tag: dict[str, Any] = {
                "id": tid,
                "hamming": ham,
                "decision_margin": dm,
                "center_px": cen,
                "corners_px": cor,
                "corners_undist_px": und,
                "family": fam,
            }
            if size > 0.0:
                tag["size_m"] = size
            if entry is not None:
                tag["poses"], tag["ambiguity_ratio"] = entry
            tags.append(tag)
        return tags

    def _count(self, n_tags: int, unknown: list[int]) -> None:
        """Frame, tag and unknown-id counters (``stats``)."""
        self.stats.frames += 1
        self.stats.tags += n_tags
        if unknown:
            self.stats.unknown_ids += len(unknown)
            for tid in unknown:
                self.stats.by_id_unknown[tid] = self.stats.by_id_unknown.get(tid, 0) + 1
