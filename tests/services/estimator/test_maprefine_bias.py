"""The detector's corner bias and the refined map's scale (services/estimator/maprefine.py).

A bundle adjustment takes its metric scale from the tag sizes, so a detector that puts
every corner b px outward (AprilTag's edge refinement does, by 0.01-0.02 px on 45-100 px
tags when the edges are aligned with the pixel grid; configs/maps/README.md) makes the
refined map too small. Steps: the seed tile (four tag sizes) on A3 sheets, laid with sheet
errors (tagvio map misprint, one sheet printed 0.5 % large); 150 synthetic downward views
at 0.4-1.0 m of the laid map, their exact corners plus 0.05 px noise plus b = 0.03 px along
each tag's diagonals; the refinement from the nominal map, with and without the bias
unknown. Result: estimated, b comes back within 0.004 px (and its sigma) and the map's
scale within 1e-4 of the laid map's; not estimated, the map is > 2.5e-4 too small
(measured: b 0.0296 +- 0.0011 px, scale error 0.5e-4; without: 4.1e-4 too small).
A tag cut by a page edge (on no sheet) takes the print scale of the page its centre is on.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.estimator.maprefine import MapPrior, RefineOptions, Sigma, refine
from tagvio.camera_model import CameraModel
from tagvio.mapgen import seed_layout, sheets_for
from tagvio.mapsheets import misprint, page_size
from tests.services.estimator.helpers import floor_views

BIAS_PX = 0.03
W, H = 1.6, 1.3


def _views(laid, cam, rng, n=150):
    """Raw corners and Detections of n downward views of ``laid`` (noise 0.05 px, corners BIAS_PX outward)."""

    def biased(_k: int, _tid: int, px: np.ndarray) -> np.ndarray:
        out = px - px.mean(axis=0)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        return px + BIAS_PX * out + rng.normal(0.0, 0.05, (4, 2))

    return floor_views(laid, cam, rng, n, biased)


def _scale(truth, refined, ids):
    """s - 1 of the similarity that best maps the refined tag centres onto the laid ones (Umeyama)."""
    P = np.array([refined.tags[t].position for t in ids])
    Q = np.array([truth.tags[t].position for t in ids])
    P, Q = P - P.mean(axis=0), Q - Q.mean(axis=0)
    return float(np.linalg.svd(Q.T @ P, compute_uv=False).sum() / (P**2).sum()) - 1.0


@pytest.fixture(scope="module")
def flight():
    """(nominal map, prior, laid map, frames, dets, camera, the page printed large)."""
    nominal = seed_layout(W, H)
    sheets = sheets_for(nominal, W, H, page_size("A3"), 0.01)
    on_sheet = {t for s in sheets for t in s.tags}
    cut = [t for t in nominal if t.id not in on_sheet]
    # the page printed large: the one with the most cut tags centred on it (and a tag of its own)
    big = max((s for s in sheets if s.tags), key=lambda s: sum(s.contains(*t.position[:2]) for t in cut)).name
    laid, _ = misprint(nominal, sheets, np.random.default_rng(4), scaled=big, scale=1.005)
    cam = CameraModel.simple(720, 480, 600.0)
    frames, dets = _views(laid, cam, np.random.default_rng(5))
    prior = MapPrior(default=Sigma(0.005, math.radians(1.0), math.radians(0.02)), sheets=sheets)
    return nominal, prior, laid, frames, dets, cam, big


@pytest.mark.parametrize("estimated", [True, False])
def test_corner_bias_estimated_keeps_the_map_scale(flight, estimated):
    """Bias estimated: b within 0.004 px and the scale within 1e-4; not: the map > 2.5e-4 small."""
    nominal, prior, laid, frames, dets, cam, _ = flight
    res = refine(nominal, cam, frames, dets, prior, RefineOptions(corner_bias=estimated))
    ids = [t for t, r in res.tags.items() if r.frames >= 20]
    assert len(ids) >= 30
    scale = _scale(laid, res.tag_map, ids)  # > 0: the refined map is too small
    if estimated:
        assert res.corner_bias_px is not None and res.corner_bias_sigma_px is not None
        assert abs(res.corner_bias_px - BIAS_PX) <= max(0.004, 3 * res.corner_bias_sigma_px), (
            res.corner_bias_px
        )
        assert res.corner_bias_sigma_px < 0.005
        assert abs(scale) <= 1e-4, scale
    else:
        assert res.corner_bias_px is None
        assert scale > 2.5e-4, scale


def test_cut_tag_takes_its_page_scale(flight):
    """A tag on no sheet whose centre lies on the page printed 0.5 % large comes out 0.5 % large."""
    nominal, prior, laid, frames, dets, cam, big = flight
    page = next(s for s in prior.sheets if s.name == big)
    on_sheet = {t for s in prior.sheets for t in s.tags}
    cut = [t.id for t in nominal if t.id not in on_sheet and page.contains(*t.position[:2])]
    res = refine(nominal, cam, frames, dets, prior)
    seen = [t for t in cut if t in res.tags and res.tags[t].frames >= 20]
    assert seen, "no cut tag on the large page seen"
    for t in seen:
        assert laid.tags[t].size / nominal.tags[t].size == pytest.approx(1.005)
        assert res.tag_map.tags[t].size / nominal.tags[t].size == pytest.approx(1.005, abs=1e-3)
