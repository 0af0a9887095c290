"""One valid message of every schema, built by hand, for codec and fuzz tests."""

from __future__ import annotations

from typing import Any

from tagvio.wire import header

_I6 = [1.0 if i % 7 == 0 else 0.0 for i in range(36)]


def _h(schema: str, seq: int = 1) -> dict[str, Any]:
    return header(schema, stamp_ns=1_700_000_000_123_456_789, seq=seq, source="test")


def tag(i: int = 5) -> dict[str, Any]:
    """One detected tag."""
    return {
        "id": i,
        "hamming": 0,
        "decision_margin": 55.5,
        "center_px": [100.0, 120.0],
        "corners_px": [[90.0, 130.0], [110.0, 130.0], [110.0, 110.0], [90.0, 110.0]],
        "corners_undist_px": [[90.1, 130.1], [110.1, 130.0], [110.0, 110.0], [90.0, 110.0]],
        "size_m": 0.128,
        "family": "tagStandard41h12",
        "poses": [
            {"p": [0.01, 0.02, 1.0], "q": [1.0, 0.0, 0.0, 0.0], "reproj_err_px": 0.1},
            {"p": [0.01, 0.02, 1.0], "q": [0.99, 0.1, 0.0, 0.0], "reproj_err_px": 0.9},
        ],
        "ambiguity_ratio": 0.11,
    }


def sample_messages() -> dict[str, dict[str, Any]]:
    """schema name -> a valid message."""
    return {
        "tagvio.Frame/1": {
            **_h("tagvio.Frame/1"),
            "camera": "down",
            "width": 4,
            "height": 2,
            "encoding": "mono8",
            "data": bytes(range(8)),
            "exposure_s": 0.008,
        },
        "tagvio.CameraInfo/1": {
            **_h("tagvio.CameraInfo/1"),
            "camera": "down",
            "width": 720,
            "height": 480,
            "K": [600.0, 0.0, 360.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0],
            "distortion_model": "plumb_bob",
            "D": [0.0, 0.0, 0.0, 0.0, 0.0],
        },
        "tagvio.Detections/1": {
            **_h("tagvio.Detections/1"),
            "camera": "down",
            "family": "tagStandard41h12",
            "tags": [tag(5), tag(1001)],
            "detector_ms": 2.5,
            "unknown_ids": [4000],
        },
        "tagvio.VisionPose/1": {
            **_h("tagvio.VisionPose/1"),
            "estimator": "iqr+fir",
            "valid": True,
            "p": [1.0, 2.0, -0.8],
            "q": [0.7071, 0.0, 0.0, 0.7071],
            "cov": _I6,
            "quality": 80,
            "n_used": 3,
            "n_tags": 4,
            "reset_counter": 0,
            "compute_ms": 0.3,
            "candidates": [
                {"id": 5, "p": [1.0, 2.0, -0.8], "q": [1.0, 0.0, 0.0, 0.0], "inlier": True, "reason": ""},
                {
                    "id": 6,
                    "p": [1.5, 2.0, -0.8],
                    "q": [1.0, 0.0, 0.0, 0.0],
                    "inlier": False,
                    "reason": "iqr x",
                },
            ],
            "v": [float("nan")] * 3,
        },
        "tagvio.Odometry/1": {
            **_h("tagvio.Odometry/1"),
            "frame": "local_frd",
            "p": [1.0, 2.0, -0.8],
            "q": [1.0, 0.0, 0.0, 0.0],
            "v": [0.0, 0.1, 0.0],
            "time_usec": 12_345_678,
        },
        "tagvio.Setpoint/1": {
            **_h("tagvio.Setpoint/1"),
            "p": [1.0, 2.0, -0.8],
            "v": [0.0, 0.0, 0.0],
            "a": [0.0, 0.0, 0.0],
            "yaw": 0.0,
            "yaw_rate": 0.0,
            "phase": "rest",
        },
        "tagvio.Truth/1": {
            **_h("tagvio.Truth/1"),
            "p": [1.0, 2.0, -0.8],
            "q": [1.0, 0.0, 0.0, 0.0],
            "v": [0.0, 0.0, 0.0],
            "w": [0.0, 0.0, 0.0],
        },
        "tagvio.Health/1": {
            **_h("tagvio.Health/1"),
            "service": "detector",
            "state": "ok",
            "uptime_s": 1.5,
            "rates_hz": {"in": 20.0},
            "latency_ms": {"process": {"p50": 2.0, "p99": 3.0}},
            "counters": {"bad_input": 0},
        },
    }
