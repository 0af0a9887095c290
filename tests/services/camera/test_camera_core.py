"""Camera service core: Frame encoding, the simulated camera's pose, velocities and schedule."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import DATA, REPO
from scipy.spatial.transform import Rotation

from services.camera import sources
from services.camera.config import Config
from services.camera.core import (
    DueTruth,
    FrameEncoder,
    FrameSchedule,
    SimCamera,
    camera_info_message,
    camera_motion,
    decode_frame,
    scaled_camera,
)
from services.camera.sources import CaptureSource, ImageSource, SourceError, list_images
from tagvio import wire
from tagvio.camera_model import CameraModel, load_camera
from tagvio.geometry import invert, transform_from_pq
from tagvio.render import Renderer
from tagvio.tagmap import load_map
from tagvio.vehicle import load_vehicle

PHOTOS = DATA / "apriltag-c"


def _truth(stamp_ns: int, p=(1.0, 1.0, -1.0), q=(1.0, 0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    return {
        **wire.header("tagvio.Truth/1", stamp_ns=stamp_ns, seq=1, source="sim"),
        "p": list(p),
        "q": list(q),
        "v": list(v),
        "w": list(w),
    }


@pytest.mark.parametrize(
    ("encoding", "jpeg"), [("mono8", False), ("bgr8", False), ("mono8", True), ("bgr8", True)]
)
def test_frame_round_trip(encoding, jpeg) -> None:
    """A real photo encoded as each kind of Frame decodes back (raw: byte-identical)."""
    img = cv2.imread(str(PHOTOS / "33369213973_9d9bb4cc96_c.jpg"), cv2.IMREAD_COLOR)
    enc = FrameEncoder("down", encoding, jpeg=jpeg, jpeg_quality=95)
    msg = wire.decode(wire.encode(enc.encode(img, stamp_ns=5, seq=1, source="t", exposure_s=0.01)))
    out = decode_frame(msg)
    ref = enc.pixels(img)
    assert (msg["width"], msg["height"]) == (799, 533)
    assert out.shape == ref.shape
    if jpeg:
        assert msg["encoding"] == "jpeg"
        assert np.abs(out.astype(int) - ref).mean() < 3.0
    else:
        assert msg["encoding"] == encoding
        assert np.array_equal(out, ref)


def test_camera_info_message_validates() -> None:
    cam = load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml")
    T_BC = load_vehicle("qr01").T_BC
    msg = camera_info_message(cam, name="down", stamp_ns=1, seq=1, source="camera", T_BC=T_BC)
    back = CameraModel.from_message(wire.decode(wire.encode(msg), expect="tagvio.CameraInfo/1"))
    assert np.allclose(back.K, cam.K) and np.allclose(back.D, cam.D)
    assert np.allclose(np.reshape(msg["T_BC"], (4, 4)), T_BC)


def test_scaled_camera_keeps_field_of_view() -> None:
    """Scaling K to another size keeps the ray through each image corner."""
    cam = CameraModel.simple(720, 480, 600.0, cx=359.5, cy=239.5)
    s = scaled_camera(cam, 1440, 960)
    assert np.allclose(s.normalize([[-0.5, -0.5]]), cam.normalize([[-0.5, -0.5]]))
    assert np.allclose(s.normalize([[1439.5, 959.5]]), cam.normalize([[719.5, 479.5]]))


def test_camera_motion_matches_finite_differences() -> None:
    """T_WC = T_WB T_BC; v_C and w_C equal the numerical derivatives of a rigidly moving camera.

    Independent construction: scipy rotations, R_WB(t) = R_WB exp([w_B] t) (w in the body
    frame), p_B(t) = p + v t; the camera is T_WB(t) T_BC.
    """
    T_BC = load_vehicle("hr01").T_BC
    q = Rotation.from_euler("xyz", [0.1, -0.2, 0.7])
    p, v, w = np.array([1.0, 2.0, -1.5]), np.array([0.3, -0.4, 0.1]), np.array([0.5, -0.2, 1.1])
    qw = q.as_quat(scalar_first=True)
    m = camera_motion(_truth(0, p, qw, v, w), T_BC)
    assert np.allclose(m.T_WC, transform_from_pq(p, qw) @ T_BC)

    def T_WC(t: float) -> np.ndarray:
        R = q * Rotation.from_rotvec(w * t)
        return transform_from_pq(p + v * t, R.as_quat(scalar_first=True)) @ T_BC

    dt = 1e-6
    v_num = (T_WC(dt)[:3, 3] - T_WC(-dt)[:3, 3]) / (2 * dt)
    dR = T_WC(0.0)[:3, :3].T @ T_WC(dt)[:3, :3]
    w_num = Rotation.from_matrix(dR).as_rotvec() / dt
    assert np.allclose(m.v_W, v_num, atol=1e-6)
    assert np.allclose(m.w_C, w_num, atol=1e-4)


def test_schedule_one_frame_per_period() -> None:
    """100 Hz truth, 20 Hz camera: every 5th truth (on the 50 ms grid) makes a frame; jumps skip."""
    s = FrameSchedule(20.0)
    due = [t for t in range(0, 1_000_000_000, 10_000_000) if s.due(t)]
    assert due == list(range(0, 1_000_000_000, 50_000_000))
    s.due(1_330_000_000)  # a 330 ms gap: one frame, the missed ones counted
    assert s.skipped == 6
    assert not s.due(1_340_000_000)
    assert s.due(1_350_000_000)


def test_schedule_first_truth_makes_a_frame_at_once() -> None:
    """A (re)started camera renders the first truth it gets, off the grid; then the grid
    resumes at the first grid point at least half a period later (no frame pair 9 ms apart)."""
    s = FrameSchedule(20.0)
    assert s.due(1_041_000_000)
    assert [t for t in range(1_051_000_000, 1_200_000_000, 10_000_000) if s.due(t)] == [
        1_101_000_000,
        1_151_000_000,
    ]
    s = FrameSchedule(20.0)
    assert s.due(1_010_000_000)
    assert not s.due(1_040_000_000)
    assert s.due(1_050_000_000)
    assert s.skipped == 0


def test_due_truth_keeps_the_frames_on_the_grid() -> None:
    """While the renderer builds, the newest truth waits (the first frame once started);
    then only due truths are kept: a late render loop never turns a frame off the grid."""
    slot = DueTruth(FrameSchedule(10.0))
    assert not slot.put(_truth(1_010_000_000)) and not slot.put(_truth(1_020_000_000))
    assert slot.take() is None  # not started: nothing to render yet
    slot.put(_truth(1_030_000_000))
    assert slot.start()
    assert slot.take()["stamp_ns"] == 1_030_000_000
    assert slot.take() is None
    # the loop is busy: 1.1 s is due, 1.11 s is not and must not replace it
    assert not slot.put(_truth(1_090_000_000))
    assert slot.put(_truth(1_100_000_000))
    assert not slot.put(_truth(1_110_000_000))
    assert slot.take()["stamp_ns"] == 1_100_000_000
    # still busy when the next due truth comes: the older one is replaced and counted
    assert slot.put(_truth(1_200_000_000)) and slot.put(_truth(1_300_000_000))
    assert slot.take()["stamp_ns"] == 1_300_000_000
    assert slot.skipped == 1
    assert not DueTruth(FrameSchedule(10.0)).start()  # no truth yet: nothing to render


def test_sim_camera_renders_the_body_pose() -> None:
    """The sim camera renders T_WB T_BC and stamps the truth's own (mid-exposure) time."""
    cam = CameraModel.simple(360, 240, 300.0)
    r = Renderer(load_map(REPO / "configs" / "maps" / "seed-737.yaml"), cam)
    T_BC = load_vehicle("qr01").T_BC
    sim = SimCamera(r, T_BC, 10.0)
    out = sim.on_truth(_truth(1_000_000_000, p=(2.0, 1.5, -1.0)))
    assert out is not None
    img, stamp = out
    assert stamp == 1_000_000_000
    T_WB = transform_from_pq([2.0, 1.5, -1.0], [1, 0, 0, 0])
    assert np.array_equal(img, r.render(T_WB @ T_BC))
    assert sim.on_truth(_truth(1_050_000_000)) is None
    # the camera sits 0.105 m ahead of the body along +x (QR01 seed extrinsics)
    assert np.allclose(invert(T_WB) @ (T_WB @ T_BC)[:, 3], [0.105, 0.0, 0.0, 1.0])


def test_image_source_reads_sorted_and_ends(tmp_path) -> None:
    src = ImageSource(str(PHOTOS), "mono8")
    src.open()
    names = [src.read().label for _ in range(3)]
    assert names == sorted(p.name for p in PHOTOS.glob("*.jpg"))
    assert src.read() is None
    assert len(list_images(str(PHOTOS / "*.jpg"))) == 3
    with pytest.raises(SourceError, match="no images"):
        ImageSource(str(tmp_path)).open()


def test_image_source_loops() -> None:
    src = ImageSource(str(PHOTOS / "*.jpg"), "bgr8", loop=True)
    src.open()
    labels = [src.read().label for _ in range(4)]
    assert labels[3] == labels[0]
    assert src.read().image.shape == (533, 799, 3)


def test_image_source_loop_plays_the_first_pass_from_memory(tmp_path, monkeypatch) -> None:
    """Looping, later passes give the first pass's pixels without reading the files again;
    past the cache budget the rest is read from disk each pass."""
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"f{k}.pgm"), np.full((4, 6), 10 * k + 1, np.uint8))
    src = ImageSource(str(tmp_path), "mono8", loop=True)
    src.open()
    first = [src.read().image for _ in range(3)]
    for f in tmp_path.glob("*.pgm"):  # gone from disk: a second pass must not need them
        f.unlink()
    again = [src.read() for _ in range(3)]
    assert [c.label for c in again] == ["f0.pgm", "f1.pgm", "f2.pgm"]
    assert all(np.array_equal(a.image, b) for a, b in zip(again, first, strict=True))
    assert not again[0].image.flags.writeable  # shared by every pass
    # a budget of two frames: the third is decoded again each pass (and fails once deleted)
    monkeypatch.setattr(sources, "LOOP_CACHE_BYTES", 2 * 24)
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"f{k}.pgm"), np.full((4, 6), k, np.uint8))
    src.open()
    assert [src.read().image[0, 0] for _ in range(3)] == [0, 1, 2]
    (tmp_path / "f2.pgm").unlink()
    assert [src.read().image[0, 0] for _ in range(2)] == [0, 1]
    with pytest.raises(SourceError, match="f2.pgm"):
        src.read()


def test_capture_source_missing_file_and_device() -> None:
    with pytest.raises(SourceError, match="does not exist"):
        CaptureSource("/nonexistent/video.avi", live=False).open()
    with pytest.raises(SourceError, match="cannot open device"):
        CaptureSource("/dev/video-not-there", live=True).open()


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="needs path"):
        Config(source="images")
    with pytest.raises(ValueError, match="jpeg_quality"):
        Config(jpeg_quality=0)


def test_source_policy_retries_as_configured_then_gives_up_with_code_1() -> None:
    """Result: on_failure=retry with max_retries=2 retries twice (degraded, the delay), then
    gives up (failed, code 1); max_retries 0 retries forever; on_failure=exit gives up at once."""
    from services.camera.core import SourcePolicy

    err = OSError("gone")
    p = SourcePolicy(on_failure="retry", max_retries=2, retry_delay_s=0.3)
    assert [p.failure(err, k).action for k in (1, 2, 3)] == ["retry", "retry", "exit"]
    v = p.failure(err, 1)
    assert (v.state, v.delay_s) == ("degraded", 0.3) and "retrying: gone" in v.message
    v = p.failure(err, 3)
    assert (v.state, v.code) == ("failed", 1) and v.message == "source failed: gone"
    assert SourcePolicy(on_failure="retry", max_retries=0).failure(err, 10_000).action == "retry"
    assert SourcePolicy(on_failure="exit").failure(err, 1).action == "exit"


@pytest.mark.parametrize(
    ("on_end", "action", "state", "code"),
    [("exit", "exit", "stopped", 0), ("fail", "exit", "failed", 1), ("hold", "hold", "degraded", 0)],
)
def test_source_policy_at_the_end_of_input(on_end: str, action: str, state: str, code: int) -> None:
    """Result: exit -> stopped, code 0; fail -> failed, code 1; hold -> keep serving CameraInfo."""
    from services.camera.core import SourcePolicy

    v = SourcePolicy(on_end=on_end).end(42)  # type: ignore[arg-type]
    assert (v.action, v.state, v.code) == (action, state, code)
    assert "end of input after 42 frames" in v.message


def test_every_render_effect_is_a_camera_key_and_reaches_the_renderer() -> None:
    """Each Effects field is a camera config key of the same name; values set there arrive as set."""
    from dataclasses import fields, replace

    from tagvio.render import Effects

    names = [f.name for f in fields(Effects)]
    assert set(names) <= {f.name for f in fields(Config)}
    cfg = replace(
        Config(),
        noise_sigma=1.5,
        shot_noise=0.1,
        exposure_s=0.004,
        motion_blur=False,
        max_blur_samples=3,
        vignetting=0.3,
        gain_jitter=0.02,
        rolling_shutter_s=0.01,
    )
    effects = Effects.from_settings(cfg)
    assert {n: getattr(effects, n) for n in names} == {n: getattr(cfg, n) for n in names}
    assert Effects.from_settings(object()) == Effects()
