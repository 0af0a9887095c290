"""The detector service end to end: a real router, the service in its own process, Frames in, Detections out."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import Inbox

from services.detector.synthetic import PlacedTag, render
from tagvio import keys, wire
from tagvio.bus import Bus
from tagvio.camera_model import CameraModel
from tagvio.geometry import transform
from tagvio.tagmap import Tag, build_map, save_map

FAM = "tagStandard41h12"
K = np.array([[600.0, 0.0, 360.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _frame(img: np.ndarray, seq: int, stamp_ns: int, encoding: str = "mono8") -> dict[str, Any]:
    data = img.tobytes() if encoding == "mono8" else cv2.imencode(".jpg", img)[1].tobytes()
    msg = wire.header("tagvio.Frame/1", stamp_ns=stamp_ns, seq=seq, source="test-camera")
    msg.update(camera="down", width=img.shape[1], height=img.shape[0], encoding=encoding, data=data)
    return msg


@pytest.mark.slow
def test_frames_to_detections_and_bad_input_counted(procs: Any, tmp_path: Path) -> None:
    """1. Start a router and `tagvio run detector` with a 2-tag map (ids 5, 120).
    2. The test process serves the CameraInfo (latched) and publishes rendered mono8 Frames of
       tags 5, 120 and 7 (7 is not in the map) until Detections come back.
    3. It publishes malformed bytes on the image key, then a JPEG Frame, then a burst of 25
       Frames in a few milliseconds.
    Result: Detections carry ids [5, 120], unknown_ids [7], the Frame's stamp_ns and seq, both
    IPPE poses with the true distance; Health counts the bad input; the JPEG frame is still
    detected (nothing crashed); of the burst fewer than 25 are served, the newest always, and
    Health counts the skipped ones as dropped (latest-only, no queue); SIGTERM stops the service with exit code 0.
    """
    tag_map = build_map([Tag(5, 0.128, np.eye(4)), Tag(120, 0.128, np.eye(4))], family=FAM)
    map_path = tmp_path / "map.yaml"
    save_map(tag_map, map_path)
    svc = procs.start("run", "detector", "--map", str(map_path), "--set", "camera_info_timeout_s=10")
    placed = [
        PlacedTag(FAM, 5, 0.128, transform(np.eye(3), [-0.3, 0.0, 1.0])),
        PlacedTag(FAM, 120, 0.128, transform(np.eye(3), [0.0, 0.05, 1.0])),
        PlacedTag(FAM, 7, 0.128, transform(np.eye(3), [0.3, 0.0, 1.0])),
    ]
    img = render(K, 720, 480, placed)
    cam = CameraModel(720, 480, K, np.zeros(5), name="down")
    info = wire.header("tagvio.CameraInfo/1", stamp_ns=1, seq=1, source="test-camera")
    info.update(cam.to_message_fields())
    info_bytes = wire.encode(info)
    dets, health = Inbox(), Inbox()
    with Bus("test-camera") as bus:
        bus.serve(keys.camera_info("uav0", "down"), lambda: info_bytes)
        bus.subscribe(keys.detections("uav0"), dets.put, expect="tagvio.Detections/1")
        bus.subscribe(keys.health("uav0", "detector"), health.put, expect="tagvio.Health/1")
        pub = bus.publisher(keys.image("uav0", "down"), heavy=True)
        stamps: dict[int, int] = {}
        got = None
        deadline = time.monotonic() + 30.0
        while got is None and time.monotonic() < deadline:
            assert svc.poll() is None, svc.stderr.read().decode() if svc.stderr else ""
            seq = pub.next_seq()
            stamps[seq] = 1_700_000_000_000_000_000 + seq * 50_000_000
            pub.put(_frame(img, seq, stamps[seq]))
            got = dets.wait_for(lambda m: len(m["tags"]) == 2 and "poses" in m["tags"][0], 0.3)
        assert got is not None, "no Detections with poses within 30 s"
        assert [t["id"] for t in got["tags"]] == [5, 120]
        assert got["unknown_ids"] == [7]
        assert got["stamp_ns"] == stamps[got["frame_seq"]]
        assert got["camera"] == "down" and got["family"] == FAM
        for t in got["tags"]:
            assert len(t["poses"]) == 2
            assert abs(t["poses"][0]["p"][2] - 1.0) < 0.01

        pub.put_bytes(b"\x93 definitely not a Frame")
        bad = health.wait_for(lambda m: m["counters"].get("bad_input", 0) >= 1, 10.0)
        assert bad is not None, "Health never counted the malformed frame"
        assert bad["counters"].get("unknown_ids", 0) >= 1
        assert "detect" in bad["latency_ms"] and "process" in bad["latency_ms"]
        assert any(k.startswith("in:") for k in bad["rates_hz"])

        seq = pub.next_seq()
        jpeg_stamp = 1_800_000_000_000_000_000
        pub.put(_frame(img, seq, jpeg_stamp, encoding="jpeg"))
        jp = dets.wait_for(lambda m: m["stamp_ns"] == jpeg_stamp, 10.0)
        assert jp is not None and [t["id"] for t in jp["tags"]] == [5, 120]

        # latest-only: a burst far faster than detection is skipped, not queued; the newest is served.
        # The image publisher drops under congestion (heavy=True), so the burst's own tail may be
        # lost in transport: the frame that must be served is one sent after the burst.
        burst = {}
        for _ in range(25):
            seq = pub.next_seq()
            burst[seq] = 1_900_000_000_000_000_000 + seq
            pub.put(_frame(img, seq, burst[seq]))
        time.sleep(0.2)
        seq = pub.next_seq()
        last = 1_900_000_000_000_000_000 + seq
        pub.put(_frame(img, seq, last))
        assert dets.wait_for(lambda m: m["stamp_ns"] == last, 10.0) is not None
        time.sleep(0.3)
        served = {m["stamp_ns"] for m in dets.items} & set(burst.values())
        assert len(served) < len(burst)
        skipped = health.wait_for(lambda m: m["counters"].get("dropped", 0) >= 1, 5.0)
        assert skipped is not None, "Health never reported dropped frames"
        assert skipped["counters"].get("stamp_in_future", 0) >= 1  # the 2027+ stamps above
        assert svc.poll() is None
    svc.terminate()
    assert svc.wait(timeout=10) == 0
