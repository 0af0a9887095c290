"""multitag against known truth: synthetic frames from a seed map, the Cramer-Rao bound,
misdecoded ids and displaced corners, the lone-tag ambiguity, the covariance frame."""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.factory import make_estimator
from services.estimator.synth import crb_body_position, make_frame
from tagvio.camera_model import CameraModel
from tagvio.geometry import invert
from tagvio.tagmap import load_map
from tagvio.vehicle import load_vehicle
from tests.conftest import REPO
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down

MAP = load_map(REPO / "configs/maps/seed-737.yaml")
T_BC = load_vehicle("qr01").T_BC


@pytest.fixture(scope="module")
def frames():
    """60 frames, 0.3 px corner noise, 5 % misdecoded ids and 5 % tags with a 12 px corner."""
    rng = np.random.default_rng(7)
    return [
        make_frame(
            rng, MAP, CAM, T_BC, stamp_ns=10**18 + k * 10**9, noise_px=0.3, p_misdecode=0.05, p_displace=0.05
        )
        for k in range(60)
    ]


def test_multitag_reaches_the_cramer_rao_bound(frames):
    """Position RMSE <= 1.3 x the CRB of the inlier corners; no frame beyond 5 sigma.

    Steps: solve each frame independently (reset between frames); CRB = inverse Fisher
    information of the true inlier corners (0.3 px) propagated to the body position.
    Result: RMSE / CRB-RMS <= 1.3 and every Mahalanobis distance <= 5.
    """
    est = make_estimator({"method": "multitag", "params": {"sigma_px": 0.3}}, MAP, T_BC, CAM)
    sq, bound, maha = [], [], []
    for f in frames:
        est.reset()
        out = est.update(f.det, None)
        assert out["valid"]
        e = np.array(out["p"]) - f.T_WB[:3, 3]
        C = crb_body_position(MAP, CAM, f.T_WC, T_BC, f.inlier_ids, 0.3)
        sq.append(e @ e)
        bound.append(np.trace(C))
        maha.append(float(np.sqrt(e @ np.linalg.solve(C, e))))
        # the reported covariance is the CRB at the estimate (same sigma): close to it
        cov = np.array(out["cov"]).reshape(6, 6)[:3, :3]
        assert np.trace(cov) == pytest.approx(np.trace(C), rel=0.2)
    ratio = np.sqrt(np.mean(sq)) / np.sqrt(np.mean(bound))
    assert ratio <= 1.3, ratio
    assert max(maha) <= 5.0


def test_multitag_rejects_exactly_the_faulty_tags(frames):
    """Every misdecoded or displaced tag is rejected with a reason; no good tag is."""
    est = make_estimator("multitag", MAP, T_BC, CAM)
    n_faults = 0
    for f in frames:
        est.reset()
        out = est.update(f.det, None)
        for c in out["candidates"]:
            if c["id"] in f.faults:
                n_faults += 1
                assert not c["inlier"] and c["reason"].startswith("multitag:"), (c, f.faults)
                if f.faults[c["id"]] == "displaced":
                    assert "corner" in c["reason"]
            else:
                assert c["inlier"], c
        assert out["n_used"] == len(f.inlier_ids)
    assert n_faults > 20


def test_per_tag_candidates_are_the_true_body_pose():
    """Noise-free: each candidate T_WB = T_WA · inv(T_CA) · T_CB equals the truth."""
    rng = np.random.default_rng(1)
    f = make_frame(rng, MAP, CAM, T_BC, stamp_ns=10**18, noise_px=0.0)
    out = make_estimator("mean", MAP, T_BC).update(f.det, None)
    for c in out["candidates"]:
        assert np.allclose(c["p"], f.T_WB[:3, 3], atol=1e-6)


def test_lone_ambiguous_tag_without_prior_gives_no_pose():
    """One fronto-parallel M tag (~40 px): both IPPE poses fit -> no pose, never a confident one.

    With a previous pose the ambiguity is resolved by it (quality capped at 30) and the
    reported covariance covers the error (a lone 40 px tag pins the rotation poorly).
    """
    tm = floor_map([(400, 0.064, 1.0, 1.0), (1, 0.256, 0.6, 0.8)])
    T_WC = looking_down(1.0, 1.0, 1.0)
    est = make_estimator({"method": "multitag", "params": {"sigma_px": 0.3}}, tm, None, CAM)
    rng = np.random.default_rng(3)
    lone = det_from_pose(tm, T_WC, [400], noise=0.3, rng=rng, stamp_ns=10**18)
    out = est.update(lone, None)
    assert not out["valid"] or out["quality"] <= 30
    # a frame with the big tag gives the prior; the next lone frame uses it
    both = det_from_pose(tm, T_WC, [1, 400], noise=0.3, rng=rng, stamp_ns=10**18 + 50_000_000)
    assert est.update(both, None)["valid"]
    lone2 = det_from_pose(tm, T_WC, [400], noise=0.3, rng=rng, stamp_ns=10**18 + 100_000_000)
    out2 = est.update(lone2, None)
    assert out2["valid"]
    e = np.array(out2["p"]) - T_WC[:3, 3]
    cov = np.array(out2["cov"]).reshape(6, 6)[:3, :3]
    assert float(np.sqrt(e @ np.linalg.solve(cov, e))) < 4.0
    assert out2["quality"] <= 30


def test_reset_counter_counts_reinitialisation_and_jumps():
    """A gap longer than prior_max_age_s adds one; a jump over jump_gate_m is held for a frame.

    The jump (0.5 m up in 50 ms) first gives no pose; a frame back on the old track is
    accepted without a reset (the jump was an outlier); two consecutive frames at the new
    height confirm it: the second is published with reset_counter + 1.
    """
    tm = floor_map([(400 + k, 0.064, 0.2 * k, 0.2) for k in range(6)])
    est = make_estimator("multitag", tm, None, CAM)
    ids = [400 + k for k in range(6)]
    t = 10**18
    assert (
        est.update(det_from_pose(tm, looking_down(0.5, 0.2, 0.8), ids, stamp_ns=t), None)["reset_counter"]
        == 0
    )
    out = est.update(det_from_pose(tm, looking_down(0.5, 0.2, 0.8), ids, stamp_ns=t + 50_000_000), None)
    assert out["reset_counter"] == 0
    out = est.update(det_from_pose(tm, looking_down(0.5, 0.2, 0.8), ids, stamp_ns=t + 2 * 10**9), None)
    assert out["reset_counter"] == 1
    t += 2 * 10**9
    heights = [1.3, 0.8, 1.3, 1.3]
    outs, flags = [], []
    for k, h in enumerate(heights):
        det = det_from_pose(tm, looking_down(0.5, 0.2, h), ids, stamp_ns=t + (k + 1) * 50_000_000)
        outs.append(est.update(det, None))
        flags.append(list(getattr(est, "inner", est).last_flags))
    assert [o["valid"] for o in outs] == [False, True, False, True]
    assert [o["reset_counter"] for o in outs] == [1, 1, 1, 2]
    assert "jump_held" in flags[0] and "reset" in flags[3]
    assert abs(outs[3]["p"][2] - looking_down(0.5, 0.2, 1.3)[2, 3]) < 0.05


def test_covariance_is_in_the_body_frame_convention():
    """Cov of (x, y, z) = propagated CRB of the body position (lever arm included)."""
    tm = MAP
    rng = np.random.default_rng(5)
    f = make_frame(rng, tm, CAM, T_BC, stamp_ns=10**18, noise_px=0.0)
    out = make_estimator({"method": "multitag", "params": {"sigma_px": 1.0}}, tm, T_BC, CAM).update(
        f.det, None
    )
    C = crb_body_position(tm, CAM, f.T_WC, T_BC, f.inlier_ids, 1.0)
    assert np.allclose(np.array(out["cov"]).reshape(6, 6)[:3, :3], C, rtol=1e-3, atol=1e-12)


def test_distorted_fisheye_camera():
    """An equidistant camera: undistortion then the joint solve recovers the pose."""
    cam = CameraModel(
        720,
        480,
        np.array([[300.0, 0, 360], [0, 300, 240], [0, 0, 1]]),
        np.array([-0.02, 0.01, -0.005, 0.001]),
        model="equidistant",
    )
    rng = np.random.default_rng(4)
    f = make_frame(rng, MAP, cam, T_BC, stamp_ns=10**18, noise_px=0.1)
    out = make_estimator("multitag", MAP, T_BC, cam).update(f.det, None)
    assert np.linalg.norm(np.array(out["p"]) - f.T_WB[:3, 3]) < 0.005
    assert invert(f.T_WC) is not None


@pytest.mark.parametrize("temporal", ["cv", "fir"])
def test_temporal_stage_smooths_a_constant_velocity_track(temporal):
    """A camera moving at 0.2 m/s, 20 Hz, 1 px noise: the temporal stage lowers the RMSE.

    The constant-velocity filter tracks without lag bias; the FIR (oldest-first taps) too at
    this speed within a few mm. Both stay within 2 x the raw error's bound.
    """
    tm = floor_map([(400 + k, 0.064, 0.15 * (k % 4), 0.15 * (k // 4)) for k in range(12)])
    ids = [400 + k for k in range(12)]
    rng = np.random.default_rng(9)
    raw = make_estimator({"method": "multitag", "params": {"temporal": "none"}}, tm, None, CAM)
    filt = make_estimator(
        {"method": "multitag", "params": {"temporal": temporal, "fir_weight": [1, 1, 1]}}, tm, None, CAM
    )
    e_raw, e_f = [], []
    for k in range(60):
        T_WC = looking_down(0.1 + 0.01 * k, 0.2, 0.9)
        det = det_from_pose(tm, T_WC, ids, stamp_ns=10**18 + k * 50_000_000, noise=1.0, rng=rng)
        a, b = raw.update(det, None), filt.update(det, None)
        if k >= 10:
            e_raw.append(np.linalg.norm(np.array(a["p"]) - T_WC[:3, 3]))
            e_f.append(np.linalg.norm(np.array(b["p"]) - T_WC[:3, 3]))
        assert b["reset_counter"] == 0
    r_raw, r_f = np.sqrt(np.mean(np.square(e_raw))), np.sqrt(np.mean(np.square(e_f)))
    if temporal == "cv":
        assert r_f < r_raw
    assert r_f < 2 * r_raw + 0.002
