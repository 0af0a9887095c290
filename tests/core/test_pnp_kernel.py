"""The compiled multi-point pose kernel against OpenCV, scipy and finite differences.

Each expected number is built independently of tagvio's algebra: residuals by
cv2.projectPoints, optima by cv2.solvePnPRefineLM (plain loss) and
scipy.optimize.least_squares (plain and robust, whitened or not), the Jacobian by central
differences of cv2.projectPoints, the damping schedule by solving the damped normal
equations of that Jacobian with numpy.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from tagvio.pnp_kernel import lm_pose, normal_matrix, residuals, sq_errors

FX, FY, CX, CY = 610.0, 604.0, 352.0, 247.0
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
PIN = (FX, FY, CX, CY)
LM_TIGHT = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 500, 1e-15)


def _scene(seed: int, m: int = 60, noise_px: float = 0.5, outliers: int = 0):
    """World points on a bumpy floor seen from ~4 m, their noisy pixels, the true (R, t), a start near it."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2, 2, (m, 2)), rng.uniform(-0.3, 0.3, m)]
    R = cv2.Rodrigues(rng.normal(size=3) * 0.2)[0]
    t = np.array([0.2, -0.1, 4.0]) + rng.normal(size=3) * 0.2
    U = _project(R, t, X) + rng.normal(size=(m, 2)) * noise_px
    if outliers:
        U[rng.choice(m, outliers, replace=False)] += rng.uniform(20, 60, (outliers, 2))
    R0 = cv2.Rodrigues(cv2.Rodrigues(R)[0].ravel() + rng.normal(size=3) * 0.03)[0]
    t0 = t + rng.normal(size=3) * 0.05
    return X, U, R0, t0


def _metric(seed: int, m: int) -> np.ndarray:
    """A per-point whitening W (M, 2, 2) like a lens's d(raw)/d(undistorted): near identity, anisotropic."""
    rng = np.random.default_rng(seed)
    return np.eye(2) * rng.uniform(0.7, 1.0, (m, 1, 1)) + rng.normal(size=(m, 2, 2)) * 0.08


def _project(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    return cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, None)[0].reshape(-1, 2)


def _resid(R, t, X, U, W=None) -> np.ndarray:
    r = _project(R, t, X) - U
    return r if W is None else np.einsum("mij,mj->mi", W, r)


def _exp(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, dtype=np.float64))[0]


def _perturbed(R, t, d):
    """Left perturbation: X_C' = exp([dθ]x) X_C + dt, d = (dt, dθ)."""
    E = _exp(d[3:])
    return E @ R, E @ t + d[:3]


def _num_jac(R, t, X, U, W=None, h=1e-6) -> np.ndarray:
    """d r / d (dt, dθ) (2M, 6) by central differences of cv2.projectPoints."""
    J = np.empty((2 * len(X), 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (_resid(*_perturbed(R, t, e), X, U, W) - _resid(*_perturbed(R, t, -e), X, U, W)).ravel() / (
            2 * h
        )
    return J


def _rho(s: np.ndarray, loss: str, k: float) -> np.ndarray:
    if loss == "huber":
        return np.where(s <= k, 0.5 * s * s, k * (s - 0.5 * k))
    if loss == "cauchy":
        return 0.5 * k * k * np.log1p((s / k) ** 2)
    return 0.5 * s * s


def _scipy_opt(X, U, R0, t0, loss: str, k: float, W=None):
    """The optimum by scipy's least_squares on (rotation vector, t); robust on the per-point norm."""

    def f(p):
        r = _resid(_exp(p[:3]), p[3:], X, U, W)
        return r.ravel() if loss == "linear" else np.sqrt((r * r).sum(axis=1))

    p0 = np.r_[cv2.Rodrigues(R0)[0].ravel(), t0]
    sol = least_squares(
        f, p0, loss=loss, f_scale=k, method="trf", x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15
    )
    return _exp(sol.x[:3]), sol.x[3:]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_plain_loss_is_opencvs_refinement(seed: int) -> None:
    """loss none: the optimum of cv2.solvePnPRefineLM (to 1e-8), residuals as cv2.projectPoints'."""
    X, U, R0, t0 = _scene(seed)
    R, t, r, Xc = lm_pose(R0, t0, X, U, None, "none", 1.0, 50, *PIN)
    rv, tv = cv2.Rodrigues(R0)[0], t0.reshape(3, 1).copy()
    rv, tv = cv2.solvePnPRefineLM(X, U, K, None, rv, tv, criteria=LM_TIGHT)
    np.testing.assert_allclose(R, cv2.Rodrigues(rv)[0], atol=1e-8)
    np.testing.assert_allclose(t, tv.ravel(), atol=1e-8)
    np.testing.assert_allclose(r, _resid(R, t, X, U), atol=1e-9)
    np.testing.assert_allclose(Xc, X @ R.T + t, atol=1e-12)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
@pytest.mark.parametrize("whiten", [False, True])
def test_robust_losses_are_scipys_optimum(loss: str, whiten: bool) -> None:
    """huber / cauchy on the per-corner norm with 15 % gross outliers: scipy's robust optimum (to 1e-7)."""
    X, U, R0, t0 = _scene(4, m=80, outliers=12)
    W = _metric(5, len(X)) if whiten else None
    R, t, r, _ = lm_pose(R0, t0, X, U, W, loss, 2.0, 100, *PIN)
    Rs, ts = _scipy_opt(X, U, R0, t0, loss, 2.0, W)
    np.testing.assert_allclose(R, Rs, atol=1e-7)
    np.testing.assert_allclose(t, ts, atol=1e-7)
    np.testing.assert_allclose(r, _resid(R, t, X, U, W), atol=1e-9)
    # the robust solution is not the plain one (the outliers would pull that one)
    _, tp, _, _ = lm_pose(R0, t0, X, U, W, "none", 2.0, 100, *PIN)
    assert np.abs(tp - t).max() > 1e-3


def test_whitened_plain_loss_is_scipys_optimum() -> None:
    """loss none with W: minimises sum |W (proj - u)|^2 (scipy, linear loss, to 1e-8)."""
    X, U, R0, t0 = _scene(6)
    W = _metric(7, len(X))
    R, t, r, _ = lm_pose(R0, t0, X, U, W, "none", 1.0, 50, *PIN)
    Rs, ts = _scipy_opt(X, U, R0, t0, "linear", 1.0, W)
    np.testing.assert_allclose(R, Rs, atol=1e-8)
    np.testing.assert_allclose(t, ts, atol=1e-8)
    np.testing.assert_allclose(r, _resid(R, t, X, U, W), atol=1e-9)


def _first_step(X, U, R0, t0, W=None):
    """One accepted LM iteration from (R0, t0) per the documented schedule, from a numerical Jacobian.

    Damping lam = 1e-6 x10 per failed attempt: (H + lam diag(H + 1e-12)) d = -J^T r, the
    first d whose cost 0.5 |r|^2 does not exceed the start's. Returns (R, t, lam used).
    """
    J = _num_jac(R0, t0, X, U, W)
    r0 = _resid(R0, t0, X, U, W).ravel()
    H, g = J.T @ J, J.T @ r0
    lam = 1e-6
    for _ in range(4):
        d = -np.linalg.solve(H + np.diag(lam * (np.diag(H) + 1e-12)), g)
        R1, t1 = _perturbed(R0, t0, d)
        if (_resid(R1, t1, X, U, W) ** 2).sum() <= (r0**2).sum():
            return R1, t1, lam
        lam *= 10
    raise AssertionError("no step accepted")


def test_first_iteration_is_the_damped_gauss_newton_step() -> None:
    """max_iter 1: one step of (H + 1e-6 diag(H)) d = -g, H and g from finite differences."""
    X, U, R0, t0 = _scene(8)
    W = _metric(9, len(X))
    R, t, _, _ = lm_pose(R0, t0, X, U, W, "none", 1.0, 1, *PIN)
    R1, t1, lam = _first_step(X, U, R0, t0, W)
    assert lam == 1e-6
    np.testing.assert_allclose(R, R1, atol=1e-9)
    np.testing.assert_allclose(t, t1, atol=1e-9)
    # and the second iteration damps with lam x 0.1
    R, t, _, _ = lm_pose(R0, t0, X, U, W, "none", 1.0, 2, *PIN)
    J = _num_jac(R1, t1, X, U, W)
    H, g = J.T @ J, J.T @ _resid(R1, t1, X, U, W).ravel()
    R2, t2 = _perturbed(R1, t1, -np.linalg.solve(H + np.diag(1e-7 * (np.diag(H) + 1e-12)), g))
    np.testing.assert_allclose(R, R2, atol=1e-9)
    np.testing.assert_allclose(t, t2, atol=1e-9)


def test_a_step_that_raises_the_cost_is_retried_with_more_damping() -> None:
    """From far off (the Gauss-Newton step overshoots), the accepted step uses lam 1e-6 x 10^k, k >= 1."""
    X, U, _, _ = _scene(10, m=12)
    R0 = _exp([-0.526, -0.363, -0.932])  # a start 1 rad and 4 m off (found by a search over starts)
    t0 = np.array([-0.769, 3.861, 5.872])
    R1, t1, lam = _first_step(X, U, R0, t0)
    assert lam == pytest.approx(1e-4)  # the scene does exercise the retry: two failed attempts
    R, t, _, _ = lm_pose(R0, t0, X, U, None, "none", 1.0, 1, *PIN)
    np.testing.assert_allclose(R, R1, atol=1e-8)
    np.testing.assert_allclose(t, t1, atol=1e-8)


def test_points_behind_the_camera_do_not_pull() -> None:
    """Points behind the camera get weight 0: the solution is that of the points in front alone.

    To 1e-5, not 1e-8: the relative-cost stop compares the decrease with the whole cost,
    which each point behind inflates by rho(1e4 k) (2e8 px^2 for the plain loss here), so the solve stops early
    (the numpy solver this kernel replaced did the same, to 2e-16).
    """
    X, U, R0, t0 = _scene(11, m=40)
    Xb = np.array([[0.0, 0.0, -20.0], [1.0, -1.0, -30.0], [0.5, 0.3, -25.0]])  # z_C < 0 near the pose
    Ub = np.array([[100.0, 100.0], [500.0, 40.0], [20.0, 400.0]])
    for loss in ("none", "cauchy"):
        R, t, _, Xc = lm_pose(R0, t0, np.r_[X, Xb], np.r_[U, Ub], None, loss, 2.0, 50, *PIN)
        Rf, tf = _scipy_opt(X, U, R0, t0, "linear" if loss == "none" else loss, 2.0)
        assert (Xc[-3:, 2] < 0).all()
        np.testing.assert_allclose(R, Rf, atol=1e-5)
        np.testing.assert_allclose(t, tf, atol=1e-5)
        assert np.abs(t - t0).max() > 1e-3  # and it did solve


def test_fewer_than_three_points_in_front_stop_at_the_start() -> None:
    """A robust solve on 2 points, or 3 points of which 1 is behind, leaves the start untouched."""
    X, U, R0, t0 = _scene(12, m=3)
    R, t, r, _ = lm_pose(R0, t0, X[:2], U[:2], None, "huber", 2.0, 10, *PIN)
    assert np.array_equal(R, R0) and np.array_equal(t, t0)
    np.testing.assert_allclose(r, _resid(R0, t0, X[:2], U[:2]), atol=1e-9)
    Xb = X.copy()
    Xb[2] = [0.0, 0.0, -50.0]
    R, t, _, _ = lm_pose(R0, t0, Xb, U, None, "none", 1.0, 10, *PIN)
    assert np.array_equal(R, R0) and np.array_equal(t, t0)
    R, t, _, _ = lm_pose(R0, t0, X, U, None, "huber", 2.0, 10, *PIN)  # three in front: it moves
    assert not np.array_equal(t, t0)


def test_no_points_and_zero_iterations() -> None:
    """M = 0 returns the start and empty arrays; max_iter 0 returns the start's residuals."""
    X, U, R0, t0 = _scene(13)
    R, t, r, Xc = lm_pose(R0, t0, X[:0], U[:0], None, "none", 1.0, 10, *PIN)
    assert np.array_equal(R, R0) and np.array_equal(t, t0) and r.shape == (0, 2) and Xc.shape == (0, 3)
    R, t, r, _ = lm_pose(R0, t0, X, U, None, "cauchy", 2.0, 0, *PIN)
    assert np.array_equal(R, R0)
    np.testing.assert_allclose(r, _resid(R0, t0, X, U), atol=1e-9)


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
def test_a_nan_pixel_leaves_the_pose_where_it_started(loss: str) -> None:
    """A NaN observation makes the cost NaN: no step is accepted, nothing is silently solved."""
    X, U, R0, t0 = _scene(14)
    U[5, 1] = np.nan
    R, t, r, _ = lm_pose(R0, t0, X, U, None, loss, 2.0, 10, *PIN)
    assert np.array_equal(R, R0) and np.array_equal(t, t0)
    assert np.isnan(r[5, 1]) and np.isfinite(np.delete(r, 5, axis=0)).all()


def test_bad_arguments_raise() -> None:
    X, U, R0, t0 = _scene(15)
    with pytest.raises(ValueError, match="loss"):
        lm_pose(R0, t0, X, U, None, "tukey", 1.0, 10, *PIN)
    with pytest.raises(ValueError, match="scale"):
        lm_pose(R0, t0, X, U, None, "cauchy", 0.0, 10, *PIN)
    with pytest.raises(ValueError, match="as many points"):
        lm_pose(R0, t0, X, U[:-1], None, "none", 1.0, 10, *PIN)
    with pytest.raises(ValueError, match="W"):
        lm_pose(R0, t0, X, U, np.ones((3, 2, 2)), "none", 1.0, 10, *PIN)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        residuals(R0, t0, X[:, :2], U, None, *PIN)


def test_non_contiguous_inputs_give_the_same_solution() -> None:
    """Strided views (a pose sliced out of a 4x4, every other point) are read as they are."""
    X, U, R0, t0 = _scene(16, m=80)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R0, t0
    a = lm_pose(T[:3, :3], T[:3, 3], X[::2], U[::2], None, "none", 1.0, 10, *PIN)
    b = lm_pose(R0.copy(), t0.copy(), X[::2].copy(), U[::2].copy(), None, "none", 1.0, 10, *PIN)
    for p, q in zip(a, b, strict=True):
        assert np.array_equal(p, q)


def test_residuals_and_scores_are_projectpoints() -> None:
    """residuals: cv2.projectPoints - U, whitened; sq_errors: its squared norms per pose, inf behind."""
    X, U, R0, t0 = _scene(17)
    W = _metric(18, len(X))
    r, Xc = residuals(R0, t0, X, U, W, *PIN)
    np.testing.assert_allclose(r, _resid(R0, t0, X, U, W), atol=1e-9)
    np.testing.assert_allclose(Xc, X @ R0.T + t0, atol=1e-12)
    hyp = np.tile(np.eye(4), (3, 1, 1))
    hyp[0, :3, :3], hyp[0, :3, 3] = R0, t0
    hyp[1, :3, :3], hyp[1, :3, 3] = _exp([0.05, 0.0, -0.02]) @ R0, t0 + 0.1
    hyp[2, :3, :3], hyp[2, :3, 3] = R0, t0 - [0.0, 0.0, 4.0]  # the floor's far half is behind
    d = sq_errors(hyp, X, U, W, *PIN)
    for h in range(2):
        np.testing.assert_allclose(
            d[h], (_resid(hyp[h, :3, :3], hyp[h, :3, 3], X, U, W) ** 2).sum(axis=1), rtol=1e-10
        )
    behind = (X @ R0.T + t0 - [0.0, 0.0, 4.0])[:, 2] <= 1e-9
    assert behind.any() and not behind.all()
    assert np.isinf(d[2, behind]).all() and np.isfinite(d[2, ~behind]).all()


@pytest.mark.parametrize("whiten", [False, True])
def test_normal_matrix_is_jtj_of_finite_differences(whiten: bool) -> None:
    X, U, R0, t0 = _scene(19)
    W = _metric(20, len(X)) if whiten else None
    J = _num_jac(R0, t0, X, U, W)
    H = normal_matrix(X @ R0.T + t0, W, FX, FY)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-6, atol=1e-6 * np.abs(H).max())
    assert np.array_equal(H, H.T)


def test_cost_rule_is_the_documented_robust_cost() -> None:
    """At the solution, no small perturbation lowers sum rho(|r|) + rho(1e4 k) per point behind."""
    X, U, R0, t0 = _scene(21, outliers=6)
    Xb = np.r_[X, [[0.0, 0.0, -30.0]]]
    Ub = np.r_[U, [[10.0, 10.0]]]
    R, t, _, _ = lm_pose(R0, t0, Xb, Ub, None, "huber", 2.0, 100, *PIN)

    def cost(Rc, tc):
        r = _resid(Rc, tc, X, U)
        return _rho(np.sqrt((r * r).sum(axis=1)), "huber", 2.0).sum() + _rho(np.array(2e4), "huber", 2.0)

    c0 = cost(R, t)
    rng = np.random.default_rng(0)
    for _ in range(50):
        assert cost(*_perturbed(R, t, rng.normal(size=6) * 1e-5)) >= c0 - 1e-9 * c0
