"""The estimator service end to end: a real router, the service in its own process,
Detections in, VisionPose out on vo/main (multitag) and vo/thesis (iqr+fir) side by side."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Inbox

from tagvio import keys, wire
from tagvio.bus import Bus
from tagvio.tagmap import save_map
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down


@pytest.mark.slow
def test_detections_to_vision_pose_and_bad_input_counted(procs: Any, tmp_path: Path) -> None:
    """1. Start a router, `tagvio run estimator` (multitag, vo/main, body = camera, K from the
       served CameraInfo) and a second instance (iqr+fir, vo/thesis).
    2. Publish Detections of 6 tags seen from a known pose until both answer.
    3. Publish malformed bytes and a Detections message with an unknown-only tag list.
    Result: VisionPose on vo/main with the true pose (< 1 mm), the Detections' stamp, 6 inliers;
    vo/thesis answers too; Health counts bad_input; SIGTERM exits 0.
    """
    tm = floor_map([(400 + k, 0.064, 0.15 * k, 0.2) for k in range(6)])
    map_path = tmp_path / "map.yaml"
    save_map(tm, map_path)
    info = wire.header("tagvio.CameraInfo/1", stamp_ns=1, seq=1, source="test-camera")
    info.update(CAM.to_message_fields())
    info["camera"] = "down"
    info_bytes = wire.encode(info)
    main = procs.start("run", "estimator", "--map", str(map_path), "--set", "vehicle_model=null")
    thesis = procs.start(
        "run",
        "estimator",
        "--map",
        str(map_path),
        "--estimator",
        "iqr+fir",
        "--name",
        "thesis",
        "--set",
        "vehicle_model=null",
    )
    T_WC = looking_down(0.4, 0.25, 0.7, yaw=0.3)
    vo, vo2, health = Inbox(), Inbox(), Inbox()
    with Bus("test-detector") as bus:
        bus.serve(keys.camera_info("uav0", "down"), lambda: info_bytes)
        info_pub = bus.publisher(keys.camera_info("uav0", "down"))
        bus.subscribe(keys.vo("uav0", "main"), vo.put, expect="tagvio.VisionPose/1")
        bus.subscribe(keys.vo("uav0", "thesis"), vo2.put, expect="tagvio.VisionPose/1")
        bus.subscribe(keys.health("uav0", "estimator-main"), health.put, expect="tagvio.Health/1")
        pub = bus.publisher(keys.detections("uav0"))
        got = got2 = None
        deadline = time.monotonic() + 35.0
        stamp = 1_700_000_000_000_000_000
        while (got is None or got2 is None) and time.monotonic() < deadline:
            for p in (main, thesis):
                assert p.poll() is None, p.stderr.read().decode() if p.stderr else ""
            info_pub.put(info)
            stamp += 50_000_000
            det = det_from_pose(tm, T_WC, [400 + k for k in range(6)], stamp_ns=stamp)
            det["seq"] = pub.next_seq()
            pub.put(det)
            got = got or vo.wait_for(lambda m: m["valid"], 0.3)
            got2 = got2 or vo2.wait_for(lambda m: m["valid"], 0.05)
        assert got is not None, "no valid VisionPose on vo/main within 35 s"
        assert got2 is not None and got2["estimator"] == "iqr+fir"
        assert got["estimator"] == "multitag" and got["n_used"] == 6 and got["n_tags"] == 6
        assert np.linalg.norm(np.array(got["p"]) - T_WC[:3, 3]) < 1e-3
        assert got["stamp_ns"] % 50_000_000 == 0 and len(got["candidates"]) == 6

        pub.put_bytes(b"\x93 definitely not Detections")
        bad = health.wait_for(lambda m: m["counters"].get("bad_input", 0) >= 1, 10.0)
        assert bad is not None, "Health never counted the malformed message"
        assert "estimate" in bad["latency_ms"]
        empty = wire.header("tagvio.Detections/1", stamp_ns=stamp + 10**9, seq=pub.next_seq(), source="t")
        empty.update(camera="down", family="tagStandard41h12", tags=[], detector_ms=0.0)
        pub.put(empty)
        none = vo.wait_for(lambda m: m["stamp_ns"] == stamp + 10**9, 10.0)
        assert none is not None and not none["valid"] and none["quality"] == -1
    for p in (main, thesis):
        p.terminate()
        assert p.wait(timeout=10) == 0
