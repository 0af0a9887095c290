"""Detector core against independent constructions: OpenCV's IPPE, rendered tags with known poses.

The pose kernel itself is compared with OpenCV in tests/core/test_tagpose_kernel.py.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.detector.config import Config, load, translate_seed
from services.detector.core import (
    DetectorCore,
    DetectorStats,
    FrameError,
    frame_to_gray,
)
from services.detector.synthetic import PlacedTag, distort, render
from tagvio import wire
from tagvio.camera_model import CameraModel
from tagvio.errors import ConfigError
from tagvio.geometry import quat_to_rot, rotation_angle, transform
from tagvio.tagmap import Tag, build_map, tag_corners_local

FAM = "tagStandard41h12"
K = np.array([[600.0, 0.0, 360.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
PINHOLE = CameraModel(720, 480, K, np.zeros(5), name="down")


@functools.cache
def _cached(cfg: Config) -> DetectorCore:
    return DetectorCore(cfg)


def _core(cfg: Config, tag_map=None, cam: CameraModel | None = None) -> DetectorCore:
    """A core with these settings; the C detector (0.4 s of decode tables) is shared per Config."""
    core = _cached(cfg)
    core.set_map(tag_map)
    core.set_camera(cam)
    core.stats = DetectorStats()
    return core


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))[0]


def _project(T_CA: np.ndarray, size: float, cam: CameraModel = PINHOLE) -> np.ndarray:
    pts = tag_corners_local(size) @ T_CA[:3, :3].T + T_CA[:3, 3]
    return cam.project(pts)


def test_corner_order_is_the_one_ippe_square_requires() -> None:
    """OpenCV documents IPPE_SQUARE's object points as (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).

    Exact projections of tag_corners_local through a known pose: IPPE_SQUARE returns that
    pose as one of its solutions (a reordered point list would not).
    """
    T = transform(_rot(0.3, -0.2, 2.0), [0.1, -0.05, 1.2])
    obj = tag_corners_local(0.2)
    img = (obj @ T[:3, :3].T + T[:3, 3]) @ K.T
    img = img[:, :2] / img[:, 2:]
    _, rvs, _tvs, _ = cv2.solvePnPGeneric(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    errs = [rotation_angle(cv2.Rodrigues(r)[0], T[:3, :3]) for r in rvs]
    assert min(errs) < 1e-8


def _one_tag(T_CA: np.ndarray, size: float, tag_id: int = 7) -> np.ndarray:
    return render(K, 720, 480, [PlacedTag(FAM, tag_id, size, T_CA)])


def test_rendered_tag_corners_pose_and_pixel_convention() -> None:
    """A tag drawn at known corners (OpenCV convention) is reported at those corners.

    The core subtracts the library's +0.5: for a frontal tag the reported corners match the
    projections of the true corners without bias (mean offset < 0.06 px; a wrong
    convention would be 0.5) and within 0.25 px, the centre within 0.1 px; for a tilted one within 0.4 px (the library's own accuracy); the best pose is the true one (< 0.5 deg, < 1 % of
    the distance) and the alternative is the flipped one with a larger error.
    """
    size = 0.128
    tag_map = build_map([Tag(7, size, np.eye(4))], family=FAM)
    core = _core(Config(quad_decimate=1.0), tag_map, PINHOLE)
    front = transform(_rot(0.0, 0.0, 0.4), [0.031, -0.017, 0.7])
    tag = core.detect(_one_tag(front, size), stamp_ns=1)["tags"][0]
    d = np.asarray(tag["corners_px"]) - _project(front, size)
    assert np.abs(d).max() < 0.25 and np.abs(d.mean(axis=0)).max() < 0.06  # no bias: 0.5 if off
    c = np.asarray(tag["center_px"]) - (K @ (front[:3, 3] / front[2, 3]))[:2]
    assert np.abs(c).max() < 0.1
    T = transform(_rot(0.5, 0.0, 0.3), [0.05, -0.03, 0.8])
    msg = core.detect(_one_tag(T, size), stamp_ns=123, seq=4, frame_seq=9, camera_name="down")
    assert [t["id"] for t in msg["tags"]] == [7]
    tag = msg["tags"][0]
    expect = _project(T, size)
    assert np.abs(np.asarray(tag["corners_px"]) - expect).max() < 0.4
    assert tag["corners_undist_px"] == tag["corners_px"]
    best, alt = tag["poses"]
    assert rotation_angle(quat_to_rot(best["q"]), T[:3, :3]) < np.radians(0.5)
    assert np.linalg.norm(np.asarray(best["p"]) - T[:3, 3]) < 0.01 * 0.8
    assert rotation_angle(quat_to_rot(alt["q"]), T[:3, :3]) > np.radians(5)
    assert best["reproj_err_px"] < alt["reproj_err_px"]
    assert 0 < tag["ambiguity_ratio"] < 0.5
    assert tag["size_m"] == size
    back = wire.decode(wire.encode(msg), expect="tagvio.Detections/1")
    assert (back["stamp_ns"], back["seq"], back["frame_seq"], back["camera"]) == (123, 4, 9, "down")
    assert back["width"] == 720 and back["height"] == 480 and back["detector_ms"] > 0


@pytest.mark.parametrize(
    "model,D",
    [("plumb_bob", [-0.28, 0.08, 0.0005, -0.0003, 0.0]), ("equidistant", [-0.03, 0.004, -0.002, 0.0003])],
)
def test_undistortion_both_models(model: str, D: list[float]) -> None:
    """A lens-distorted view (ideal render resampled through the model): raw corners follow
    the distorted projection, undistorted corners the pinhole one, and the pose is right.
    """
    cam = CameraModel(720, 480, K, np.array(D), model=model, name="lens")  # type: ignore[arg-type]
    T = transform(_rot(0.2, -0.3, 0.8), [0.25, 0.12, 0.9])
    size = 0.128
    img = distort(_one_tag(T, size), cam)
    tag_map = build_map([Tag(7, size, np.eye(4))], family=FAM)
    core = _core(Config(quad_decimate=1.0), tag_map, cam)
    tag = core.detect(img, stamp_ns=1)["tags"][0]
    raw_expect = _project(T, size, cam)
    ideal_expect = _project(T, size, PINHOLE)
    assert np.abs(np.asarray(tag["corners_px"]) - ideal_expect).max() > 2.0  # the lens matters here
    assert np.abs(np.asarray(tag["corners_px"]) - raw_expect).max() < 0.4
    assert np.abs(np.asarray(tag["corners_undist_px"]) - ideal_expect).max() < 0.4
    best = tag["poses"][0]
    assert rotation_angle(quat_to_rot(best["q"]), T[:3, :3]) < np.radians(1.5)
    assert np.linalg.norm(np.asarray(best["p"]) - T[:3, 3]) < 0.01


def test_ids_not_in_map_are_dropped_and_counted() -> None:
    """Two tags drawn, the map has one: the other is listed in unknown_ids, not in tags."""
    tags = [
        PlacedTag(FAM, 3, 0.1, transform(np.eye(3), [-0.12, 0.0, 0.7])),
        PlacedTag(FAM, 150, 0.1, transform(np.eye(3), [0.12, 0.0, 0.7])),
    ]
    img = render(K, 720, 480, tags)
    tag_map = build_map([Tag(150, 0.1, np.eye(4))], family=FAM)
    core = _core(Config(), tag_map, PINHOLE)
    msg = core.detect(img, stamp_ns=1)
    assert [t["id"] for t in msg["tags"]] == [150]
    assert msg["unknown_ids"] == [3]
    assert core.stats.unknown_ids == 1 and core.stats.by_id_unknown == {3: 1}
    free = _core(Config(), None, PINHOLE).detect(img, stamp_ns=1)
    assert [t["id"] for t in free["tags"]] == [3, 150]
    assert all("poses" not in t for t in free["tags"])  # no map and no tag_size: no size, no pose


def test_no_pose_without_camera_or_with_wrong_size_camera() -> None:
    """Never a pose from a missing or mismatched calibration: corners only, counted."""
    T = transform(np.eye(3), [0.0, 0.0, 0.6])
    img = _one_tag(T, 0.1)
    none = _core(Config(tag_size=0.1)).detect(img, stamp_ns=1)["tags"][0]
    assert "poses" not in none and none["corners_undist_px"] == none["corners_px"]
    other = CameraModel(640, 480, K, np.array([-0.3, 0.1, 0, 0, 0]))
    core = _core(Config(tag_size=0.1), None, other)
    tag = core.detect(img, stamp_ns=1)["tags"][0]
    assert "poses" not in tag and tag["corners_undist_px"] == tag["corners_px"]
    assert core.stats.camera_size_mismatch == 1


def _flip_cell(img: np.ndarray, cx: float, cy: float, px_per_cell: int, r: int, c: int) -> np.ndarray:
    out = img.copy()
    x0 = round(cx - 4.5 * px_per_cell) + c * px_per_cell
    y0 = round(cy - 4.5 * px_per_cell) + r * px_per_cell
    block = out[y0 : y0 + px_per_cell, x0 : x0 + px_per_cell]
    out[y0 : y0 + px_per_cell, x0 : x0 + px_per_cell] = np.where(block > 128, 0, 255)
    return out


def test_max_hamming_knob() -> None:
    """A tag with one flipped data bit: found with hamming 1 at max_hamming 2, not at 0.

    The tag is drawn axis-aligned with 12 px cells on pixel boundaries, so a cell can be
    inverted exactly; the test searches a cell whose flip leaves a hamming-1 decode.
    """
    cell = 12
    cx, cy = 200.0 - 0.5, 160.0 - 0.5  # cell edges on pixel edges (OpenCV convention)
    H = np.array([[5.0 * cell, 0.0, cx], [0.0, 5.0 * cell, cy], [0.0, 0.0, 1.0]])
    canvas = np.full((320, 400), 0.75, dtype=np.float32)
    from tagvio.raster import draw_tag

    draw_tag(canvas, FAM, 42, H)
    img = np.clip(canvas * 255 + 0.5, 0, 255).astype(np.uint8)
    loose = _core(Config(quad_decimate=1.0, max_hamming=2))
    strict = _core(Config(quad_decimate=1.0, max_hamming=0))
    assert [t["hamming"] for t in strict.detect(img, stamp_ns=1)["tags"]] == [0]
    for r in range(9):
        for c in range(9):
            bad = _flip_cell(img, cx, cy, cell, r, c)
            tags = loose.detect(bad, stamp_ns=1)["tags"]
            if [(t["id"], t["hamming"]) for t in tags] == [(42, 1)]:
                assert strict.detect(bad, stamp_ns=1)["tags"] == []
                return
    pytest.fail("no single-cell flip gave a hamming-1 decode")


def test_decode_sharpening_reaches_the_library_as_a_double() -> None:
    """pupil-apriltags 1.0.4 casts decode_sharpening to int; the core sets the double itself."""
    core = DetectorCore(Config(decode_sharpening=0.25, quad_decimate=1.5, nthreads=2, refine_edges=False))
    assert core._lib.settings == {
        "nthreads": 2,
        "quad_decimate": 1.5,
        "quad_sigma": 0.0,
        "refine_edges": False,
        "decode_sharpening": 0.25,
    }


def test_frame_to_gray_encodings() -> None:
    """mono8 (zero copy), bgr8 and JPEG frames give the same grey image; bad JPEGs raise."""
    gray = _one_tag(transform(np.eye(3), [0.0, 0.0, 0.6]), 0.1)
    h, w = gray.shape
    base = {"width": w, "height": h}
    assert np.array_equal(frame_to_gray({**base, "encoding": "mono8", "data": gray.tobytes()}), gray)
    bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    assert np.array_equal(frame_to_gray({**base, "encoding": "bgr8", "data": bgr.tobytes()}), gray)
    ok, jpg = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    dec = frame_to_gray({**base, "encoding": "jpeg", "data": jpg.tobytes()})
    assert dec.shape == gray.shape and np.abs(dec.astype(int) - gray).mean() < 2
    with pytest.raises(FrameError, match="does not decode"):
        frame_to_gray({**base, "encoding": "jpeg", "data": b"\xff\xd8 not a jpeg"})
    with pytest.raises(FrameError, match="frame says"):
        frame_to_gray({"width": w + 1, "height": h, "encoding": "jpeg", "data": jpg.tobytes()})


def test_config_seed_names_and_validation(tmp_path) -> None:
    """The seed apriltag_ros file's names load; a bad value names the file and key."""
    seed = tmp_path / "tag.yaml"
    seed.write_text(
        "apriltag:\n  ros__parameters:\n    family: Standard41h12\n    size: 0.027\n"
        "    max_hamming: 0\n    decimate: 1.0\n    threads: 2\n    refine-edges: 1\n    z_up: false\n"
    )
    cfg = load(seed)
    assert (cfg.family, cfg.max_hamming, cfg.quad_decimate, cfg.nthreads, cfg.refine_edges) == (
        "tagStandard41h12",
        0,
        1.0,
        2,
        True,
    )
    assert translate_seed({"blur": 0.8}, "x") == {"quad_sigma": 0.8}
    bad = tmp_path / "bad.yaml"
    bad.write_text("quad_decimate: 0.5\n")
    with pytest.raises(ConfigError, match="bad.yaml.*quad_decimate"):
        load(bad)
    with pytest.raises(ConfigError, match="max_hamming"):
        load(None, {"max_hamming": 5})
    with pytest.raises(ConfigError, match="family"):
        load(None, {"family": "tag99h1"})
    assert Config().family == ""


def test_ambiguity_floor() -> None:
    """ambiguity_ratio = max(err_best, f) / max(err_alt, f): plain ratio at f = 0, 1 when f dominates."""
    T = transform(_rot(0.4, 0.1, 0.2), [0.05, 0.0, 0.9])
    img = _one_tag(T, 0.128)
    plain = _core(Config(tag_size=0.128), None, PINHOLE).detect(img, stamp_ns=1)["tags"][0]
    b, a = (p["reproj_err_px"] for p in plain["poses"])
    assert plain["ambiguity_ratio"] == pytest.approx(b / a)
    floored = _core(Config(tag_size=0.128, ambiguity_floor_px=50.0), None, PINHOLE).detect(img, stamp_ns=1)
    assert floored["tags"][0]["ambiguity_ratio"] == 1.0


def test_poses_on_rendered_map_frames_against_truth() -> None:
    """tagvio.render.Renderer frames of the seed map (qr01-picam lens, 2 DN noise) from 1.0-1.4 m.

    Per detected tag, the best pose vs the truth T_CA = inv(T_WC) T_WA: for the XL and L tags
    (0.256 / 0.128 m) the median position error is below 0.3 % of the distance and the median
    rotation error below 1 deg; the best solution is the right one for >= 95 % of them. Every
    message validates against the schema (the service publishes without re-checking).
    """
    from tagvio.camera_model import load_camera
    from tagvio.geometry import invert
    from tagvio.render import Effects, Renderer
    from tagvio.tagmap import load_map, seed_size_class

    repo = Path(__file__).resolve().parents[3]
    tag_map = load_map(repo / "configs" / "maps" / "seed-737.yaml")
    cam = load_camera(repo / "configs" / "cameras" / "qr01-picam.yaml")
    r = Renderer(tag_map, cam, Effects(noise_sigma=2.0), seed=1)
    core = _core(Config(), tag_map, cam)
    pos, rot, right = [], [], []
    for x, y, h, yaw in [(1.2, 1.0, 1.0, 0.3), (2.5, 1.7, 1.2, 2.0), (3.6, 2.2, 1.4, -1.0)]:
        T_WC = transform(_rot(0.05, -0.08, yaw), [x, y, -h])
        T_CW = invert(T_WC)
        msg = core.detect(r.render(T_WC), stamp_ns=1)
        wire.decode(wire.encode(msg), expect="tagvio.Detections/1")  # the service skips this check
        for t in msg["tags"]:
            if seed_size_class(t["id"]) not in ("XL", "L"):
                continue
            T_true = T_CW @ tag_map.get(t["id"]).T_WA
            best, alt = t["poses"]
            e_b = rotation_angle(quat_to_rot(best["q"]), T_true[:3, :3])
            e_a = rotation_angle(quat_to_rot(alt["q"]), T_true[:3, :3])
            d = np.linalg.norm(T_true[:3, 3])
            pos.append(np.linalg.norm(np.asarray(best["p"]) - T_true[:3, 3]) / d)
            rot.append(np.degrees(e_b))
            right.append(e_b <= e_a)
    assert len(pos) >= 15
    assert np.median(pos) < 0.003
    assert np.median(rot) < 1.0
    assert np.mean(right) >= 0.95
