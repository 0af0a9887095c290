"""libapriltag's detection structs read by tagvio.apriltag_kernel against independent readers.

- The struct layout: 112 bytes, as apriltag.h lays it out on 64-bit platforms.
- The same zarray read by ctypes (one ``string_at`` per detection, split by a structured
  dtype with apriltag.h's offsets): the same ids, hamming, margins and coordinates, exactly.
- pupil-apriltags' own Detector on the same image and knobs: the same detections, its
  coordinates 0.5 px larger (the library's pixel-centre convention).
- Malformed input: a negative count, a null data pointer, a null detection.
"""

from __future__ import annotations

import ctypes

import numpy as np
import pupil_apriltags
import pytest

from services.detector.config import Config
from services.detector.core import PIXEL_OFFSET, make_detector
from services.detector.synthetic import PlacedTag, render
from tagvio.apriltag_kernel import DETECTION_BYTES, read_detections
from tagvio.geometry import transform
from tagvio.tagfamily import DEFAULT_FAMILY

K = np.array([[600.0, 0.0, 360.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
# apriltag_detection_t (apriltag.h): family*, int id, int hamming, float decision_margin,
# (pad), matd_t* H, double c[2], double p[4][2]
STRUCT = np.dtype(
    {
        "names": ["id", "hamming", "decision_margin", "c", "p"],
        "formats": ["<i4", "<i4", "<f4", ("<f8", (2,)), ("<f8", (4, 2))],
        "offsets": [8, 12, 16, 32, 48],
        "itemsize": 112,
    }
)


def _image() -> np.ndarray:
    """Six tags at different ranges and tilts, ids of all four size classes."""
    tags = [
        PlacedTag(DEFAULT_FAMILY, tid, size, transform(np.eye(3), [x, y, z]))
        for tid, size, x, y, z in [
            (3, 0.256, -0.35, -0.1, 1.6),
            (150, 0.128, 0.1, -0.15, 1.2),
            (151, 0.128, 0.45, 0.3, 1.5),
            (420, 0.064, -0.05, 0.18, 0.9),
            (999, 0.064, 0.18, -0.02, 0.8),
            (1005, 0.032, -0.2, 0.15, 0.6),
        ]
    ]
    return render(K, 720, 480, tags)


def test_struct_size_is_the_librarys() -> None:
    assert DETECTION_BYTES == 112 == STRUCT.itemsize


def test_the_same_numbers_as_ctypes_and_as_pupil_apriltags() -> None:
    """1. Detect six rendered tags with the core's C detector (LibDetector.zarray).
    2. Read it with the kernel and, independently, with ctypes and a structured dtype.
    3. Detect the same image with pupil_apriltags.Detector, the same knobs (sharpening 1.0:
       pupil passes the knob as an int).
    Result: kernel == ctypes exactly (the offset subtracted); pupil's corners and centres
    are the kernel's + 0.5 exactly, its ids, hamming and margins equal.
    """
    cfg = Config(decode_sharpening=1.0)  # pupil's Detector truncates the knob to an int (0.25 -> 0)
    det = make_detector(cfg, DEFAULT_FAMILY)
    img = _image()
    with det.zarray(img) as za:
        n = int(za.size)
        ids, ham, margin, centers, corners = read_detections(za.data, n, PIXEL_OFFSET)
        ptrs = (ctypes.c_void_p * n).from_address(za.data)
        rec = np.frombuffer(b"".join(ctypes.string_at(p, 112) for p in ptrs), STRUCT)
    assert n == 6
    assert ids.dtype == np.int64 and ham.dtype == np.int64 and margin.dtype == np.float64
    np.testing.assert_array_equal(ids, rec["id"])
    np.testing.assert_array_equal(ham, rec["hamming"])
    np.testing.assert_array_equal(margin, rec["decision_margin"].astype(np.float64))
    np.testing.assert_array_equal(centers, rec["c"] - PIXEL_OFFSET)
    np.testing.assert_array_equal(corners, rec["p"] - PIXEL_OFFSET)
    assert corners.shape == (6, 4, 2) and centers.shape == (6, 2)

    pupil = pupil_apriltags.Detector(
        families=DEFAULT_FAMILY,
        nthreads=cfg.nthreads,
        quad_decimate=cfg.quad_decimate,
        quad_sigma=cfg.quad_sigma,
        refine_edges=int(cfg.refine_edges),
        decode_sharpening=cfg.decode_sharpening,
    )
    theirs = sorted(pupil.detect(img), key=lambda d: d.tag_id)
    order = np.argsort(ids)
    assert [d.tag_id for d in theirs] == sorted([3, 150, 151, 420, 999, 1005]) == ids[order].tolist()
    for d, i in zip(theirs, order.tolist(), strict=True):
        assert d.hamming == ham[i]
        assert np.float32(d.decision_margin) == np.float32(margin[i])
        np.testing.assert_array_equal(np.asarray(d.center), centers[i] + PIXEL_OFFSET)
        np.testing.assert_array_equal(np.asarray(d.corners), corners[i] + PIXEL_OFFSET)
    det.close()


def test_malformed_input_raises() -> None:
    with pytest.raises(ValueError, match="negative"):
        read_detections(0, -1, 0.5)
    with pytest.raises(ValueError, match="without data"):
        read_detections(0, 3, 0.5)
    null = (ctypes.c_void_p * 2)(None, None)
    with pytest.raises(ValueError, match="null pointer"):
        read_detections(ctypes.addressof(null), 2, 0.5)
    ids, _, _, _, corners = read_detections(0, 0, 0.5)
    assert ids.shape == (0,) and corners.shape == (0, 4, 2)
