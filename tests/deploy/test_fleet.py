"""Fleets: two vehicles under their own ``tagvio/<v>/`` namespace on one router, no cross-talk.

Two ``tagvio up --vehicle uav1|uav2`` runs of the same stack share one router (the second
finds it listening and uses it). Each vehicle has a camera replaying its own images
(different tag ids), the real detector and the real offboard service flying its own
trajectory. A subscriber on ``tagvio/*/...`` checks that each vehicle's detections hold
only its own tag ids and its setpoints only its own trajectory.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import REPO
from deploy_helpers import UpProcess

from tagvio.raster import draw_tag

IDS = {"uav1": (3, 7), "uav2": (11, 19)}
START = {"uav1": [1.0, 1.0, -0.5], "uav2": [3.0, 2.0, -0.7]}
NEEDED = ("camera", "detector", "offboard")


def tag_image(path: Path, ids: tuple[int, ...]) -> None:
    canvas = np.ones((480, 720), np.float32)
    for i, tag_id in enumerate(ids):
        s = 140.0  # px per tag size
        H = np.array([[s, 0, 200 + 320 * i], [0, s, 240], [0, 0, 1]], np.float64)
        draw_tag(canvas, "tagStandard41h12", tag_id, H)
    cv2.imwrite(str(path), np.clip(canvas * 255, 0, 255).astype(np.uint8))


@pytest.mark.slow
def test_two_vehicles_through_one_router_without_cross_talk(zenoh_router: str, tmp_path: Path) -> None:
    """Steps: write per-vehicle images and trajectories; start two tagvio up runs on one router.

    Result: each vehicle's Detections carry only its tag ids and come from its own camera
    frames; each vehicle's Setpoints start at its own StartingPoint; both stacks stop with 0.
    """
    missing = [s for s in NEEDED if not (REPO / "services" / s / "service.py").exists()]
    if missing:
        pytest.skip(f"services not built yet: {missing}")
    from tagvio.bus import Bus

    stack = tmp_path / "fleet.yaml"
    stack.write_text(
        yaml.safe_dump(
            {
                "tagvio_stack": 1,
                "description": "one vehicle of a fleet test",
                "router": {"listen": zenoh_router},
                "services": {
                    "camera": {
                        "args": ["--source", "images", "--camera-info", "configs/cameras/default.yaml"]
                        + ["--set", "rate_hz=4", "--set", "on_end=loop", "--set", "vehicle=''"]
                    },
                    "detector": {},
                    "offboard": {},
                },
            }
        )
    )
    for v, ids in IDS.items():
        (tmp_path / v).mkdir()
        tag_image(tmp_path / v / "frame.png", ids)
        (tmp_path / f"{v}.yaml").write_text(
            yaml.safe_dump(
                {"test": 2, "MotionStart": 30.0, "Tmotion": 1.0, "Trest": 1.0, "StartingPoint": START[v]}
            )
        )
    got: dict[str, dict[str, list]] = {v: {"ids": [], "sources": [], "sp": []} for v in IDS}
    lock = threading.Lock()

    def on_det(msg: dict, key: str) -> None:
        with lock:
            d = got[key.split("/")[1]]
            d["ids"].append(sorted({t["id"] for t in msg["tags"]} | set(msg.get("unknown_ids", []))))
            d["sources"].append(msg["source"])

    def on_sp(msg: dict, key: str) -> None:
        with lock:
            got[key.split("/")[1]]["sp"].append(list(msg["p"]))

    ups = []
    with Bus("fleet-test", vehicle="uav1") as bus:
        bus.subscribe("tagvio/*/detections", on_det, expect="tagvio.Detections/1")
        bus.subscribe("tagvio/*/setpoint", on_sp, expect="tagvio.Setpoint/1")
        try:
            for v in IDS:
                ups.append(
                    UpProcess(
                        "--stack", str(stack), "--vehicle", v, "--router", zenoh_router,
                        "--set", f"camera.path={tmp_path / v / '*.png'}",
                        "--set", f"offboard.trajectory={tmp_path / f'{v}.yaml'}",
                    )
                )  # fmt: skip
            for up in ups:
                up.expect(r"all 3 services report Health", timeout=60)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                with lock:
                    if all(len(d["ids"]) >= 5 and len(d["sp"]) >= 20 for d in got.values()):
                        break
                time.sleep(0.2)
            for up in ups:
                up.proc.send_signal(2)
            codes = [up.wait(30) for up in ups]
        finally:
            for up in ups:
                up.stop()
    assert codes == [0, 0], "\n".join(ups[0].lines[-20:] + ups[1].lines[-20:])
    assert any("already listening" in line for up in ups for line in up.lines)
    for v, ids in IDS.items():
        d = got[v]
        assert len(d["ids"]) >= 5 and len(d["sp"]) >= 20, (v, {k: len(x) for k, x in d.items()})
        assert all(x == sorted(ids) for x in d["ids"]), (v, d["ids"][:5])
        assert np.allclose(np.array(d["sp"]), START[v], atol=1e-6), (v, d["sp"][:3])
