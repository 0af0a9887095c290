"""The camera service end to end: a real router, the service in its own process, a Bus here.

Photos: AprilRobotics/apriltag test/data (NASA Kennedy, CC BY-SA 2.0; tests/data/apriltag-c).
"""

from __future__ import annotations

import itertools
import threading
import time

import cv2
import numpy as np
import pytest
from conftest import DATA, REPO

from services.camera.core import decode_frame
from tagvio import keys, wire
from tagvio.bus import Bus
from tagvio.camera_model import load_camera
from tagvio.geometry import transform_from_pq
from tagvio.render import Effects, Renderer
from tagvio.tagmap import load_map
from tagvio.vehicle import load_vehicle

PHOTOS = DATA / "apriltag-c"
pytestmark = pytest.mark.slow


class Inbox:
    """Messages of one key, collected by a subscriber callback."""

    def __init__(self) -> None:
        self.items: list[dict] = []
        self._cv = threading.Condition()

    def __call__(self, msg: dict, _key: str) -> None:
        with self._cv:
            self.items.append(msg)
            self._cv.notify_all()

    def wait(self, n: int, timeout: float) -> list[dict]:
        deadline = time.monotonic() + timeout
        with self._cv:
            while len(self.items) < n and time.monotonic() < deadline:
                self._cv.wait(max(0.0, deadline - time.monotonic()))
            return list(self.items)


def _wait_exit(p, timeout: float) -> int:
    try:
        return p.wait(timeout=timeout)
    except Exception:
        p.kill()
        _out, err = p.communicate()
        raise AssertionError(f"process did not exit: {err.decode()[-2000:]}") from None


@pytest.mark.parametrize("encoding", ["mono8"])  # bgr8: same path, covered in test_camera_core
def test_images_source_publishes_the_photos_byte_identical(procs, encoding) -> None:
    """`tagvio run camera --source images` on the 3 apriltag-c photos.

    1. subscribe to the image key and the health key here;
    2. start the camera service in its own process (rate 0: as fast as subscribers keep up);
    3. collect the frames; query the latched CameraInfo while it runs.
    Result: 3 frames, in file-name order, whose pixels equal cv2.imread of each file
    (IMREAD_GRAYSCALE for mono8, IMREAD_COLOR for bgr8) byte for byte; CameraInfo has the
    photos' size (K scaled from the 720x480 calibration); exit code 0 at the end of input.
    """
    files = sorted(PHOTOS.glob("*.jpg"))
    assert len(files) == 3
    frames = Inbox()
    with Bus("test") as bus:
        bus.subscribe(keys.image(), frames, expect="tagvio.Frame/1")
        p = procs.start(
            "run",
            "camera",
            "--source",
            "images",
            "--path",
            str(PHOTOS),
            "--set",
            "rate_hz=0",
            "--set",
            f"encoding={encoding}",
            "--set",
            "wait_subscribers_s=20",
        )
        got = frames.wait(3, 30.0)
        info = bus.get(keys.camera_info(), expect="tagvio.CameraInfo/1", timeout=5.0)
        rc = _wait_exit(p, 20.0)
    assert rc == 0, p.stderr.read().decode()[-2000:]
    assert [m["seq"] for m in got] == [1, 2, 3]
    flag = cv2.IMREAD_GRAYSCALE if encoding == "mono8" else cv2.IMREAD_COLOR
    for msg, f in zip(got, files, strict=True):
        ref = cv2.imread(str(f), flag)
        assert msg["encoding"] == encoding
        assert bytes(msg["data"]) == ref.tobytes(), f"{f.name} differs"
        assert np.array_equal(decode_frame(msg), ref)
    if info is not None:  # the service may already be gone after the last frame
        assert (info["width"], info["height"]) == (799, 533)


def test_sim_source_renders_truth_at_the_frame_rate(procs) -> None:
    """Sim source: Truth at 100 Hz in, Frames at 10 Hz out, each the render of T_WB T_BC.

    Effects off (noise, vignetting), so the frame can be compared exactly with a local
    Renderer at the same pose. Stamps are truth stamps: the first one the service got
    (a frame at once), then the ones on the 100 ms grid.
    """
    frames = Inbox()
    cam = load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml")
    with Bus("test-sim") as bus:
        bus.subscribe(keys.image(), frames, expect="tagvio.Frame/1")
        truth_pub = bus.publisher(keys.truth())
        p = procs.start(
            "run",
            "camera",
            "--source",
            "sim",
            "--set",
            "rate_hz=10",
            "--set",
            "noise_sigma=0",
            "--set",
            "vignetting=0",
        )
        info = None
        deadline = time.monotonic() + 30.0
        while info is None and time.monotonic() < deadline:
            info = bus.get(keys.camera_info(), expect="tagvio.CameraInfo/1", timeout=1.0)
        assert info is not None, "no CameraInfo served"
        t0 = 2_000_000_000_000_000_000
        k = 0
        deadline = time.monotonic() + 40.0  # the renderer builds its textures first
        while len(frames.items) < 5 and time.monotonic() < deadline:
            msg = {
                **wire.header("tagvio.Truth/1", stamp_ns=t0 + k * 10_000_000, seq=k + 1, source="sim"),
                "p": [2.0 + 0.0001 * k, 1.5, -1.0],
                "q": [1.0, 0.0, 0.0, 0.0],
                "v": [0.0, 0.0, 0.0],
                "w": [0.0, 0.0, 0.0],
            }
            truth_pub.put(msg)
            k += 1
            time.sleep(0.01)
        got = frames.wait(5, 2.0)
        p.terminate()
        assert _wait_exit(p, 10.0) == 0
    assert len(got) >= 5
    stamps = [m["stamp_ns"] for m in got]
    assert all((s - t0) % 10_000_000 == 0 for s in stamps)
    assert all((s - t0) % 100_000_000 == 0 for s in stamps[1:])
    assert all(b - a >= 50_000_000 for a, b in itertools.pairwise(stamps))
    assert all(m["exposure_s"] == pytest.approx(0.008) for m in got)
    assert np.allclose(info["K"], cam.K.reshape(-1))
    T_BC = load_vehicle("qr01").T_BC
    r = Renderer(load_map(REPO / "configs" / "maps" / "seed-737.yaml"), cam, Effects(exposure_s=0.008))
    last = got[-1]
    k = (last["stamp_ns"] - t0) // 10_000_000
    T_WB = transform_from_pq([2.0 + 0.0001 * k, 1.5, -1.0], [1, 0, 0, 0])
    assert np.array_equal(decode_frame(last), r.render(T_WB @ T_BC))


def test_failing_device_reports_and_exits_nonzero(procs, tmp_path) -> None:
    """A device that cannot be opened: Health 'failed' naming it, then exit 1 (after 2 retries)."""
    health = Inbox()
    with Bus("test-fail") as bus:
        bus.subscribe(keys.health(service="*"), health, expect="tagvio.Health/1")
        p = procs.start(
            "run",
            "camera",
            "--source",
            "device",
            "--set",
            "device=/dev/video-not-there",
            "--set",
            "on_failure=retry",
            "--set",
            "max_retries=2",
            "--set",
            "retry_delay_s=0.2",
        )
        rc = _wait_exit(p, 30.0)
        time.sleep(0.3)
    assert rc == 1
    states = [(h["state"], h.get("message", "")) for h in health.items if h["source"] == "camera"]
    assert any(s == "degraded" and "retrying" in m for s, m in states), states
    assert any(s == "failed" and "video-not-there" in m for s, m in states), states


def test_video_at_its_end_fails_when_configured(procs, tmp_path) -> None:
    """A 4-frame video with on_end=fail: 4 frames published, Health 'failed' (end of input), exit 1."""
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    for i in range(4):
        w.write(np.full((120, 160, 3), 40 * i, np.uint8))
    w.release()
    frames, health = Inbox(), Inbox()
    with Bus("test-video") as bus:
        bus.subscribe(keys.image(), frames, expect="tagvio.Frame/1")
        bus.subscribe(keys.health(service="*"), health, expect="tagvio.Health/1")
        p = procs.start(
            "run",
            "camera",
            "--source",
            "video",
            "--path",
            str(path),
            "--set",
            "rate_hz=0",
            "--set",
            "on_end=fail",
        )
        rc = _wait_exit(p, 30.0)
        got = frames.wait(4, 2.0)
    assert rc == 1
    assert len(got) == 4
    assert [int(decode_frame(m).mean() + 0.5) for m in got] == pytest.approx([0, 40, 80, 120], abs=3)
    assert any(h["state"] == "failed" and "end of input" in h.get("message", "") for h in health.items)
