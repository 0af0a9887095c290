"""A refined map's per-tag sigmas: read from its blocks, and multitag weighs each tag by its own.

Synthetic nadir frames (0.2 px corner noise) of nine 64 mm tags 0.2 m apart, seen from 0.8 m.
The believed map has tag 404 2.5 mm off (1.9 px at 0.8 m: under the 3 px rejection, so
without sigmas it pulls the pose) and says so: 5 mm for 404, as for a tag the refining
flight never saw, 0 for the others (solved). Independent reference: the true camera pose the frames
are rendered from.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.estimator.factory import make_estimator
from tagvio.errors import MapError
from tagvio.tagmap import DEFAULT_PRIOR_SIGMA_M, Tag, TagMap, build_map, load_map, map_sigmas, save_map
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down

TRUE = floor_map([(400 + 3 * r + c, 0.064, 0.2 * c, 0.2 * r) for r in range(3) for c in range(3)])
IDS = sorted(TRUE.tags)
OFF_ID, OFF_M = 404, 0.0025
NOMINAL_M = 0.005


def _believed(sigmas: dict[int, float] | None) -> TagMap:
    """TRUE with tag 404 OFF_M off along x, each tag carrying its sigma (None: the map says none)."""
    tags = []
    for t in TRUE:
        T = t.T_WA.copy()
        if t.id == OFF_ID:
            T[0, 3] += OFF_M
        tags.append(Tag(t.id, t.size, T, None if sigmas is None else sigmas[t.id]))
    return build_map(tags)


def _errors(tag_map: TagMap, n: int = 40) -> tuple[np.ndarray, list[np.ndarray]]:
    """Position errors (m) of the camera over n frames around the map's centre, and the covariances."""
    est = make_estimator("multitag", tag_map, np.eye(4), CAM)
    rng = np.random.default_rng(11)
    errs, covs = [], []
    for k in range(n):
        T_WC = looking_down(0.2 + 0.002 * k, 0.2, 0.8)
        det = det_from_pose(TRUE, T_WC, IDS, stamp_ns=10**18 + k * 50_000_000, noise=0.2, rng=rng)
        vp = est.update(det, None)
        assert vp["valid"], est.last_flags
        errs.append(np.linalg.norm(np.array(vp["p"]) - T_WC[:3, 3]))
        covs.append(np.array(vp["cov"]).reshape(6, 6))
    return np.array(errs), covs


def test_a_tag_the_map_knows_poorly_barely_counts() -> None:
    """Without sigmas the 2.5 mm error of one tag in nine moves the pose by millimetres (a shift
    of one tag reads as a tilt of the camera, and the tilt as a lateral shift at 0.8 m); with
    them the pose is as good as on the true map (within 20 %)."""
    sig = {i: (NOMINAL_M if i == OFF_ID else 0.0) for i in IDS}
    plain, _ = _errors(_believed(None))
    weighted, _ = _errors(_believed(sig))
    truth, _ = _errors(TRUE)
    assert np.median(plain) > np.median(truth) + 1e-3  # the off tag pulls
    assert np.median(weighted) < 1.2 * np.median(truth)


def test_equal_sigmas_keep_the_pose_and_widen_the_covariance_by_the_map_term() -> None:
    """All tags at one sigma and one depth, a first frame (no motion prior to blend with): the same
    pose as without sigmas (to the um the solver stops at); the covariance times 1 + 4 (f sigma / z)^2 / sigma_px^2 (the map's
    error moves a tag's four corners together)."""
    s = 0.0004
    base, cov0 = _errors(TRUE, n=1)
    same, cov1 = _errors(build_map([dataclasses.replace(t, sigma_m=s) for t in TRUE]), n=1)
    np.testing.assert_allclose(same, base, atol=1e-5)  # to the solver's stopping tolerance (um)
    sigma_px = 0.5  # multitag's default corner sigma
    factor = 1.0 + 4.0 * (CAM.fx * s / 0.8) ** 2 / sigma_px**2
    np.testing.assert_allclose(np.diag(cov1[0])[:3], np.diag(cov0[0])[:3] * factor, rtol=0.01)  # factor 2.44


def test_map_sigmas_from_provenance_prior_and_sheets(tmp_path) -> None:
    """Solved tags, and unseen tags on a solved sheet: 0; the others their prior (their own, their
    sheet's, the default); a map that was not refined: none; a bad prior: MapError naming it."""
    m = floor_map([(i, 0.064, 0.1 * i, 0.0) for i in range(1, 7)])
    extra = {
        "prior": {
            "sigma_position_m": 0.004,
            "tags": {4: {"sigma_position_m": 0.0001}},
            "sheets": {"s2": {"sigma_position_m": 0.0002}},
        },
        "sheets": [{"name": "s1", "tags": [2]}, {"name": "s2", "tags": [5]}],
        "provenance": {"tags": {"1": {"frames": 30}, "6": {"frames": 2}}, "sheets": {"s1": {"tags": 1}}},
    }
    assert map_sigmas(m, extra) == {1: 0.0, 2: 0.0, 3: 0.004, 4: 0.0001, 5: 0.0002, 6: 0.0}
    assert map_sigmas(m, {k: v for k, v in extra.items() if k != "provenance"}) == {}
    assert map_sigmas(m, {"provenance": {"tags": {}}})[3] == DEFAULT_PRIOR_SIGMA_M
    path = tmp_path / "refined.yaml"
    save_map(m, path, extra)
    loaded = load_map(path)
    assert loaded.tags[1].sigma_m == 0.0 and loaded.tags[3].sigma_m == 0.004
    save_map(m, path, {"prior": extra["prior"]})
    assert all(t.sigma_m is None for t in load_map(path))
    bad = dict(extra, prior={"tags": {3: {"sigma_position_m": "five"}}})
    with pytest.raises(MapError, match="x.yaml: prior.tags.3"):
        map_sigmas(m, bad, "x.yaml")
    with pytest.raises(MapError, match="x.yaml: provenance.tags"):
        map_sigmas(m, dict(extra, provenance={"tags": {"one": {}}}), "x.yaml")
