"""The refined map's position sigmas, and their summary in the report (apps/maprefine.py).

Most of a well-observed tag's sigma is the map frame's: how far the anchors and the nominal
prior leave the whole map free to shift and turn. Independent construction: the seed tile
on A3 sheets laid with sheet errors, the anchor sheets at their place up to a measurement
error drawn from their sigmas (0.2 mm / 0.02 deg); 150 synthetic downward views, exact
corners plus 0.1 px noise; refined with one anchor sheet, then with four far apart.
The sigmas must be the size of the errors found against the laid map (in the map frame,
no fit), and four anchors must tie the map tighter than one.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from apps.maprefine import position_sigma, report_md
from services.estimator.maprefine import MapPrior, RefineOptions, Sigma, refine
from tagvio.camera_model import CameraModel
from tagvio.mapgen import seed_layout, sheets_for
from tagvio.mapsheets import misprint, page_size
from tests.services.estimator.helpers import floor_views

W, H = 1.6, 1.3
CAM = CameraModel.simple(720, 480, 600.0)
ANCHOR = Sigma(0.0002, math.radians(0.02), math.radians(0.02), 0.0002)


def _refined(anchors: list[str]):
    """(laid map, refinement result) with ``anchors`` measured."""
    nominal = seed_layout(W, H)
    sheets = sheets_for(nominal, W, H, page_size("A3"), 0.01)
    laid, _ = misprint(
        nominal, sheets, np.random.default_rng(4), anchors={a: (0.0002, 0.02) for a in anchors}
    )
    noise = np.random.default_rng(5)
    frames, dets = floor_views(
        laid, CAM, np.random.default_rng(6), 150, lambda k, t, px: px + noise.normal(0, 0.1, (4, 2))
    )
    prior = MapPrior(
        default=Sigma(0.005, math.radians(1.0), math.radians(0.02)),
        sheets=sheets,
        sheet_sigmas=dict.fromkeys(anchors, ANCHOR),
    )
    return laid, refine(nominal, CAM, frames, dets, prior, RefineOptions(max_frames=0))


@pytest.fixture(scope="module")
def results():
    return {n: _refined(a) for n, a in (("one", ["r3c1"]), ("four", ["r1c3", "r3c1", "r3c6", "r4c3"]))}


def _z(laid, res) -> float:
    """RMS over the tags seen in >= 20 frames of (horizontal error / its sigma), per axis."""
    z = [
        (np.asarray(res.tag_map.tags[i].position[:2]) - laid.tags[i].position[:2]) / t.sigma_position_m[:2]
        for i, t in res.tags.items()
        if t.frames >= 20
    ]
    return float(np.sqrt(np.mean(np.square(z))))


def test_sigmas_are_the_size_of_the_errors(results):
    """Measured: RMS of error / sigma 0.52 (one anchor), 0.70 (four)."""
    for laid, res in results.values():
        assert 0.3 < _z(laid, res) < 3.0, _z(laid, res)


def test_four_anchors_tie_the_map_tighter_than_one(results):
    """Measured: median position sigma 0.51 mm with one anchor sheet, 0.21 mm with four."""
    one, four = (position_sigma(results[n][1]) for n in ("one", "four"))
    assert one is not None and four is not None and min(one["tags"], four["tags"]) > 20
    assert four["median"] < 0.7 * one["median"], (one, four)
    res = results["four"][1]
    sig = [float(np.linalg.norm(t.sigma_position_m)) * 1e3 for t in res.tags.values() if t.frames >= 20]
    assert (four["median"], four["max"]) == (round(float(np.median(sig)), 4), round(max(sig), 4))
    assert f"median {four['median']:.3f} mm" in report_md(res, seed_layout(W, H), Path("r.mcap"))
