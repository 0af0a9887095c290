"""The thesis methods' documented behaviour on hand-made cases (services/estimator/README.md).

Each case builds a Detections message whose per-tag body positions are known exactly
(tests/services/estimator/helpers.py), runs the method through make_estimator, and checks
which tags were kept and the resulting pose.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.config import Config, make_params, translate_seed
from services.estimator.factory import make_estimator
from services.estimator.fir import Fir
from services.estimator.methods.iqr import fences, weighted_quantile
from tagvio.config import load_config
from tagvio.errors import ConfigError
from tests.services.estimator.helpers import det_with_body_positions

XL, L, M, S = 0.256, 0.128, 0.064, 0.032


def run(method: str, positions, sizes, ekf=None, **params):
    det, tm = det_with_body_positions(positions, sizes)
    est = make_estimator({"method": method, "params": params}, tm)
    out = est.update(det, ekf)
    verdict = {c["id"]: (c["inlier"], c["reason"]) for c in out["candidates"]}
    return out, verdict


def kept(verdict) -> set[int]:
    return {i for i, (ok, _) in verdict.items() if ok}


# --- IQR --------------------------------------------------------------------------------


def test_iqr_one_tag_is_kept():
    """1 tag: the quartiles are the tag itself; it is kept and is the pose."""
    out, v = run("iqr", {1: (1.0, 2.0, -1.0)}, {1: M})
    assert kept(v) == {1}
    assert out["valid"] and np.allclose(out["p"], [1.0, 2.0, -1.0])


def test_iqr_two_tags_are_both_kept_even_far_apart():
    """2 tags: the fences of two points always contain them (nothing can be an outlier)."""
    out, v = run("iqr", {1: (0.0, 0.0, -1.0), 400: (5.0, 0.0, -1.0)}, {1: XL, 400: M})
    assert kept(v) == {1, 400}
    # size-weighted mean: XL weight 64, M weight 4
    assert out["p"][0] == pytest.approx(5.0 * 4 / 68)


def test_iqr_three_tags_weight_decides():
    """3 tags: a light (S) tag far off is rejected when two heavy tags agree...

    ... and with equal weights three points cannot expose an outlier (documented)."""
    pos = {1: (1.0, 1.0, -1.0), 100: (1.01, 1.0, -1.0), 1000: (3.0, 1.0, -1.0)}
    out, v = run("iqr", pos, {1: XL, 100: L, 1000: S})
    assert kept(v) == {1, 100}
    assert v[1000][1].startswith("iqr: x 3.000 outside")
    assert out["p"][0] == pytest.approx((64 * 1.0 + 16 * 1.01) / 80)
    _, v = run("iqr", pos, {1: M, 100: M, 1000: M})
    assert kept(v) == {1, 100, 1000}


def test_iqr_twenty_tags_rejects_the_outliers_and_keeps_the_last_element():
    """20 tags (spread +-1 cm, two gross outliers): exactly the outliers go.

    The original's inclusive cumulative sum always dropped the last element of each sorted
    axis; here the heaviest tag with the largest z (an inlier) is kept.
    """
    truth = np.array([2.0, 1.0, -1.2])
    offs = np.linspace(-0.01, 0.01, 18)
    pos = {400 + k: tuple(truth + [offs[k], offs[(5 * k) % 18], offs[(7 * k) % 18]]) for k in range(18)}
    pos[400 + 18] = tuple(truth + [0.5, 0, 0])
    pos[400 + 19] = tuple(truth + [0, -0.4, 0.3])
    pos[100] = tuple(truth + [0, 0, 0.01])  # an L tag at the top of the z range
    sizes = {i: M for i in pos} | {100: L}
    out, v = run("iqr", pos, sizes)
    assert kept(v) == set(pos) - {418, 419}
    assert np.linalg.norm(np.array(out["p"]) - truth) < 0.01


def test_weighted_quantile_is_symmetric():
    """Mid-point weighted quantiles: reversing the data mirrors the quartiles."""
    x = np.array([0.0, 1.0, 2.0, 10.0])
    w = np.array([1.0, 4.0, 4.0, 1.0])
    assert weighted_quantile(x, w, 0.25) == pytest.approx(-weighted_quantile(-x, w, 0.75))
    lo, hi = fences(x, w, 0.25, 1.5)
    assert lo < 1.0 < 2.0 < hi < 10.0


# --- two-size, jbo, mean --------------------------------------------------------------------


def test_two_size_keeps_m_and_s_when_m_is_the_largest():
    """Biggest class M: M and S are kept (the original dropped S, ORIGINAL-CODE.md 6.3)."""
    _, v = run("two-size", {400: (0, 0, -1), 1000: (0, 0, -1), 1001: (0, 0, -1)}, {400: M, 1000: S, 1001: S})
    assert kept(v) == {400, 1000, 1001}


def test_two_size_takes_the_classes_present():
    """XL + M + S without L: XL and M are the two largest present (V4 took XL + the empty L)."""
    _, v = run("two-size", {1: (0, 0, -1), 400: (0, 0, -1), 1000: (0, 0, -1)}, {1: XL, 400: M, 1000: S})
    assert kept(v) == {1, 400}
    assert "two-size" in v[1000][1]
    _, v = run(
        "two-size",
        {1: (0, 0, -1), 400: (0, 0, -1), 1000: (0, 0, -1)},
        {1: XL, 400: M, 1000: S},
        two_size_classes=1,
    )
    assert kept(v) == {1}


def test_jbo_takes_the_largest_then_lowest_id():
    """JBO: the largest tag wins over lower ids of smaller tags; among equals the lowest id."""
    out, v = run("jbo", {5: (1, 0, -1), 7: (2, 0, -1), 3: (3, 0, -1)}, {5: L, 7: L, 3: M})
    assert kept(v) == {5}
    assert out["p"] == pytest.approx([1, 0, -1])


def test_mean_uses_size_weights():
    """Weighted mean with frame_weight [1, 4, 16, 64] (S, M, L, XL)."""
    out, _ = run("mean", {1: (0, 0, -1), 1000: (1, 0, -1)}, {1: XL, 1000: S})
    assert out["p"][0] == pytest.approx(1 / 65)


# --- EUC ------------------------------------------------------------------------------------


def ekf_at(p):
    return {"schema": "tagvio.Odometry/1", "stamp_ns": 10**18, "p": list(p), "q": [1, 0, 0, 0]}


def test_euc_stops_at_the_first_threshold_that_keeps_enough():
    """Distances 0.02, 0.08, 0.5 m; ratio 0.6: 0.05 keeps 1/3, 0.06, 0.07 too, 0.08 keeps 2/3 -> stop."""
    pos = {400: (0.02, 0, -1), 401: (0.08, 0, -1), 402: (0.5, 0, -1)}
    det, tm = det_with_body_positions(pos, {i: M for i in pos})
    est = make_estimator({"method": "euc", "params": {"euc_outlier_ratio": 0.6}}, tm)
    out = est.update(det, ekf_at((0, 0, -1)))
    inner = est.filters[0]
    assert inner.last_threshold == pytest.approx(0.08)
    assert inner.last_iterations == 4
    assert {c["id"] for c in out["candidates"] if c["inlier"]} == {400, 401}


def test_euc_iteration_limit_keeps_everything_and_flags_it():
    """All tags 1 m away, 5 iterations of +1 cm: the loop ends at the limit and keeps all."""
    pos = {400: (1.0, 0, -1), 401: (-1.0, 0, -1)}
    det, tm = det_with_body_positions(pos, {i: M for i in pos})
    est = make_estimator({"method": "euc", "params": {"euc_dist_iteration": 5}}, tm)
    out = est.update(det, ekf_at((0, 0, -1)))
    assert est.filters[0].last_iterations == 5
    assert "euc_iteration_limit" in est.last_flags
    assert all(c["inlier"] for c in out["candidates"]) and out["valid"]


def test_euc_compares_body_with_body():
    """Exact body candidates of a vehicle with a 0.105 m lever arm: all kept at 5 cm.

    The original compared camera positions with the EKF body position and had to grow
    the threshold past the lever arm.
    """
    from tagvio.vehicle import load_vehicle
    from tests.services.estimator.helpers import det_from_pose, floor_map, looking_down

    tm = floor_map([(400 + k, M, 0.2 * k, 0.1) for k in range(5)])
    T_BC = load_vehicle("qr01").T_BC
    T_WC = looking_down(0.4, 0.1, 0.8)
    det = det_from_pose(tm, T_WC, [400 + k for k in range(5)])
    T_WB = T_WC @ np.linalg.inv(T_BC)
    est = make_estimator("euc", tm, T_BC)
    out = est.update(det, ekf_at(T_WB[:3, 3]))
    assert est.filters[0].last_iterations == 1
    assert np.allclose(out["p"], T_WB[:3, 3], atol=1e-6)


def test_euc_without_reference_keeps_all():
    """No EKF and no previous pose: nothing rejected, flagged."""
    pos = {400: (1.0, 0, -1), 401: (-1.0, 0, -1)}
    det, tm = det_with_body_positions(pos, {i: M for i in pos})
    est = make_estimator("euc", tm)
    out = est.update(det, None)
    assert out["valid"] and "euc_no_reference" in est.last_flags


# --- FIR ------------------------------------------------------------------------------------


def test_fir_weights_oldest_first():
    """Taps [1, 3]: the newest sample weighs 3/4."""
    f = Fir((1.0, 3.0), reset_gap_s=1.0)
    q = np.array([1.0, 0, 0, 0])
    f.push(0, np.array([0.0, 0, 0]), q)
    p, _ = f.push(100_000_000, np.array([4.0, 0, 0]), q)
    assert p[0] == pytest.approx(3.0)


def test_fir_resets_after_a_gap():
    """After a dropout longer than fir_reset_gap_s the stale poses are not mixed in."""
    f = Fir((1.0, 1.0, 1.0), reset_gap_s=0.5)
    q = np.array([1.0, 0, 0, 0])
    for k in range(3):
        f.push(k * 50_000_000, np.array([0.0, 0, 0]), q)
    p, _ = f.push(2 * 50_000_000 + 600_000_000, np.array([1.0, 0, 0]), q)
    assert p[0] == pytest.approx(1.0)
    assert f.resets == 1


def test_fir_is_quaternion_sign_safe():
    """q and -q in the window: the mean is that rotation (the original's linear FIR broke)."""
    f = Fir((1.0, 1.0), reset_gap_s=1.0)
    q = np.array([0.5, 0.5, 0.5, 0.5])
    f.push(0, np.zeros(3), q)
    _, qm = f.push(10, np.zeros(3), -q)
    assert abs(float(qm @ q)) == pytest.approx(1.0)


def test_iqr_fir_through_the_factory_resets_on_gap():
    """iqr+fir: a pose after a 1 s gap equals the new frame's pose."""
    det1, tm = det_with_body_positions({400: (0, 0, -1)}, {400: M}, stamp_ns=10**18)
    det2, _ = det_with_body_positions({400: (1, 0, -1)}, {400: M}, stamp_ns=10**18 + 10**9)
    est = make_estimator("iqr+fir", tm)
    est.update(det1, None)
    out = est.update(det2, None)
    assert out["estimator"] == "iqr+fir" and out["p"][0] == pytest.approx(1.0)


# --- factory and seed parameters -------------------------------------------------------------


@pytest.mark.parametrize(
    "spec", ["jbo", "two-size", "iqr", "euc", "mean", "iqr+fir", "two-size+iqr+fir", "multitag+fir"]
)
def test_factory_builds(spec):
    """Every documented spec builds and reports its name."""
    _, tm = det_with_body_positions({400: (0, 0, -1)}, {400: M})
    assert make_estimator(spec, tm).name == spec


@pytest.mark.parametrize("spec", ["nope", "fir", "fir+iqr", "multitag+iqr", ""])
def test_factory_rejects(spec):
    """Unknown names, a leading fir and chained multitag are errors naming the spec."""
    _, tm = det_with_body_positions({400: (0, 0, -1)}, {400: M})
    with pytest.raises(ConfigError):
        make_estimator(spec, tm)


def test_bad_param_is_named():
    """A wrong parameter name or type raises ConfigError naming it."""
    with pytest.raises(ConfigError, match="fir_wieght"):
        make_params({"fir_wieght": [1]})
    with pytest.raises(ConfigError, match="euc_dist_max"):
        make_params({"euc_dist_max": "far"})


def test_seed_files_translate(tmp_path):
    """The seed's node configs load as estimator configs (map = the same file)."""
    from services.estimator.config import SEED_IGNORED
    from tests.conftest import REPO

    c737 = load_config(
        Config, REPO / "configs/maps/seed-737.yaml", translate=translate_seed, ignore=SEED_IGNORED
    )
    assert c737.estimator == "jbo" and c737.map.endswith("seed-737.yaml")
    assert c737.yaw_cam == -90 and c737.offset_camera_body == (0.035, 0.15, -0.1)
    c1545 = load_config(
        Config, REPO / "configs/maps/seed-1545.yaml", translate=translate_seed, ignore=SEED_IGNORED
    )
    assert c1545.estimator == "iqr+fir"
    assert c1545.params["iqr_quantile"] == 0.125 and c1545.params["fir_weight"] == [1, 1, 1, 1, 1]
    c513 = load_config(
        Config, REPO / "configs/maps/seed-513.yaml", translate=translate_seed, ignore=SEED_IGNORED
    )
    assert c513.estimator == "jbo"  # a V0/V1-era file: one tag
    v4 = tmp_path / "v4.yaml"
    v4.write_text(
        "node:\n  ros__parameters:\n    limit_to_big_sizes: 2\n    outliers_filter_choice: 2\n    fir: 1\n"
    )
    cv4 = load_config(Config, v4, translate=translate_seed, ignore=SEED_IGNORED)
    assert cv4.estimator == "two-size+euc+fir" and cv4.params["two_size_classes"] == 2
