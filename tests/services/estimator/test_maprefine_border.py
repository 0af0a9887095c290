"""Tags at the image border are left out of the map refinement (services/estimator/maprefine.py).

AprilTag still decodes a tag that the image border cuts, but fits its quad to the border: on
the laid flights every corner 1-17 px off lay within 0.12 tag widths of the border
(configs/maps/README.md). Here: the seed tile on A3 sheets, laid with sheet errors; 150
synthetic downward views at 0.4-1.0 m, exact corners plus 0.05 px noise, and every corner
within 0.1 tag widths of the border moved inward by 0.08 widths (so still within the 0.2 widths
the refinement leaves out), as the detector does.
Independent reference: the laid map the views are made from, compared in shape (after the
rigid best fit), since the gauge is the nominal prior's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.estimator.maprefine import MapPrior, RefineOptions, Sigma, off_border, refine
from tagvio.camera_model import CameraModel
from tagvio.mapgen import seed_layout, sheets_for
from tagvio.mapsheets import misprint, page_size
from tests.services.estimator.helpers import floor_views

W, H = 1.6, 1.3
MARGIN = 0.2  # RefineOptions.border_margin, tag widths
CAM = CameraModel.simple(720, 480, 600.0)


def _width(px: np.ndarray) -> float:
    """The tag's width in the image: the larger span of its corners."""
    return float(np.ptp(px, axis=0).max())


def _near(px: np.ndarray, widths: float = MARGIN) -> np.ndarray:
    """Per corner: within ``widths`` tag widths (at least 2 px) of the image border."""
    m = max(2.0, widths * _width(px))
    x, y = px[:, 0], px[:, 1]
    return (x < m) | (y < m) | (x > CAM.width - 1 - m) | (y > CAM.height - 1 - m)


def _views(laid, rng, n=150):
    """Raw corners, Detections and the (frame, id) spoiled of n views (corners within 0.1 widths moved in)."""
    spoiled: set[tuple[int, int]] = set()
    centre = np.array([CAM.width - 1, CAM.height - 1]) / 2

    def detected(k: int, tid: int, px: np.ndarray) -> np.ndarray:
        px = px + rng.normal(0.0, 0.05, (4, 2))
        near = _near(px, 0.1)
        if not near.any():
            return px
        spoiled.add((k, tid))
        inward = (centre - px) / np.linalg.norm(centre - px, axis=1, keepdims=True)
        return px + 0.08 * _width(px) * near[:, None] * inward

    frames, dets = floor_views(laid, CAM, rng, n, detected)
    return frames, dets, spoiled


def _shape_rms(truth, refined, ids) -> float:
    """RMS tag-centre error (m) after the rigid best fit of the refined map onto the laid one."""
    P = np.array([refined.tags[t].position for t in ids])
    Q = np.array([truth.tags[t].position for t in ids])
    Pc, Qc = P - P.mean(axis=0), Q - Q.mean(axis=0)
    U, _, Vt = np.linalg.svd(Pc.T @ Qc)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    return float(np.sqrt((((Pc @ R.T) - Qc) ** 2).sum(axis=1).mean()))


@pytest.fixture(scope="module")
def flight():
    """(laid map, nominal, prior, frames, dets, observations spoiled)."""
    nominal = seed_layout(W, H)
    sheets = sheets_for(nominal, W, H, page_size("A3"), 0.01)
    laid, _ = misprint(nominal, sheets, np.random.default_rng(4))
    frames, dets, spoiled = _views(laid, np.random.default_rng(5))
    prior = MapPrior(default=Sigma(0.005, math.radians(1.0), math.radians(0.02)), sheets=sheets)
    return laid, nominal, prior, frames, dets, spoiled


def test_off_border_leaves_out_exactly_the_tags_near_the_border(flight):
    """Every tag with a corner within the margin (the spoiled ones among them), and no other;
    margin 0 keeps all."""
    frames, spoiled = flight[3], flight[5]
    kept, left = off_border(frames, CAM.width, CAM.height, MARGIN)
    near = {(k, tid) for k, (_, tags) in enumerate(frames) for tid, c in tags if _near(c).any()}
    assert left == len(near) and spoiled <= near and len(spoiled) > 20
    assert [(s, [t for t, _ in tags]) for s, tags in kept] == [
        (s, [t for t, _ in tags if (k, t) not in near]) for k, (s, tags) in enumerate(frames)
    ]
    assert off_border(frames, CAM.width, CAM.height, 0.0) == (frames, 0)


def test_border_tags_left_out_keep_the_map_shape(flight):
    """With the default margin the shape error is an eighth of what the spoiled corners make of it."""
    laid, nominal, prior, frames, dets, spoiled = flight
    out = {}
    for margin in (MARGIN, 0.0):
        res = refine(nominal, CAM, frames, dets, prior, RefineOptions(max_frames=0, border_margin=margin))
        ids = [t for t, r in res.tags.items() if r.frames >= 20]
        out[margin] = (_shape_rms(laid, res.tag_map, ids), res)
    kept, spoilt = out[MARGIN], out[0.0]
    assert kept[1].border_left_out >= len(spoiled) and spoilt[1].border_left_out == 0
    assert kept[0] < 0.5 * spoilt[0], (kept[0], spoilt[0])
    assert kept[0] < 0.08e-3  # measured 0.039 mm kept, 0.302 mm spoiled
