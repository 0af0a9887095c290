"""The C detector built ahead (in a thread, as the service does at start-up) against one built in place."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import modules_imported

from services.detector.config import Config
from services.detector.core import DetectorCore
from services.detector.libapriltag import Building, CDetector
from services.detector.synthetic import PlacedTag, render
from tagvio.camera_model import CameraModel
from tagvio.geometry import transform
from tagvio.tagfamily import DEFAULT_FAMILY
from tagvio.tagmap import Tag, build_map

K = np.array([[600.0, 0.0, 360.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def test_built_in_a_thread_detects_exactly_the_same() -> None:
    """1. Render tags 5 and 120 of tagStandard41h12 (5 in the map, 120 not).
    2. Detect with a core whose C detector came from Building (a thread) and with one that
       built its own.
    Result: the two messages are equal in everything but the measured detector_ms.
    """
    tag_map = build_map([Tag(5, 0.128, np.eye(4))], family=DEFAULT_FAMILY)
    cam = CameraModel(720, 480, K, np.zeros(5), name="down")
    img = render(
        K,
        720,
        480,
        [
            PlacedTag(DEFAULT_FAMILY, 5, 0.128, transform(np.eye(3), [-0.2, 0.0, 1.0])),
            PlacedTag(DEFAULT_FAMILY, 120, 0.128, transform(np.eye(3), [0.2, 0.05, 1.1])),
        ],
    )
    cfg = Config()
    ahead = DetectorCore(cfg, tag_map, cam, built=Building(cfg.family_for(tag_map), cfg.max_hamming).result())
    here = DetectorCore(cfg, tag_map, cam)
    a = ahead.detect(img, stamp_ns=7, seq=1)
    b = here.detect(img, stamp_ns=7, seq=1)
    ahead.close()
    here.close()
    a.pop("detector_ms")
    b.pop("detector_ms")
    assert [t["id"] for t in a["tags"]] == [5] and a["unknown_ids"] == [120]
    assert "poses" in a["tags"][0]
    assert a == b


def test_build_errors_and_mismatches_are_raised() -> None:
    """An unknown family fails in result() (the caller's thread), not silently in the builder;
    a C detector of another max_hamming, or one already closed, is refused by the core.
    """
    with pytest.raises(ValueError, match="tagNope"):
        Building("tagNope", 2).result()
    c = CDetector(DEFAULT_FAMILY, 1)
    with pytest.raises(ValueError, match="max_hamming 1"):
        DetectorCore(Config(max_hamming=2), built=c)
    c.close()
    c.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        DetectorCore(Config(max_hamming=1), built=c)


def test_family_for() -> None:
    """The configured family wins, then the map's, then tagStandard41h12."""
    m36 = build_map([Tag(1, 0.1, np.eye(4))], family="tag36h11")
    assert Config(family="tag16h5").family_for(m36) == "tag16h5"
    assert Config().family_for(m36) == "tag36h11"
    assert Config().family_for(None) == DEFAULT_FAMILY


def test_service_module_defers_the_heavy_imports() -> None:
    """Importing the service (and finding the C library) loads neither cv2, pupil_apriltags nor
    zenoh: they are imported while the decode table builds (start-up order, README).
    """
    code = "import services.detector.service\nfrom tagvio.apriltag_c import library_path\nlibrary_path()"
    assert modules_imported(code, ["cv2", "pupil_apriltags", "zenoh"]) == []
