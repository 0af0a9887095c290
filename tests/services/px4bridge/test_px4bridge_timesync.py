"""The TIMESYNC offset estimator alone (services/px4bridge/timesync.py), on synthetic round trips."""

from __future__ import annotations

import random

from services.px4bridge.timesync import TimesyncEstimator


def _round_trips(
    est: TimesyncEstimator,
    *,
    n: int,
    offset_ns: int,
    skew: float = 0.0,
    base_ns: int = 1_000_000,
    jitter_ns: int = 0,
    t0_ns: int = 10**18,
    period_ns: int = 100_000_000,
    seed: int = 0,
) -> int:
    """Feed n requests at 10 Hz through a link of base + U(0, jitter) per leg; returns the last t."""
    rng = random.Random(seed)
    t = t0_ns
    for _ in range(n):
        up = base_ns + rng.randint(0, jitter_ns)
        down = base_ns + rng.randint(0, jitter_ns)
        remote = t + up + offset_ns + round(skew * (t + up - t0_ns))
        est.add(t, remote, t + up + down)
        t += period_ns
    return t


def test_exact_without_jitter_and_bounded_by_half_width() -> None:
    """Symmetric fixed delays: the offset is exact; the half-width is the delay (the bound)."""
    est = TimesyncEstimator()
    _round_trips(est, n=20, offset_ns=37_000_000_000)
    assert est.converged and abs(est.offset_ns - 37e9) < 1
    assert abs(est.uncertainty_ns - 1_000_000) < 1


def test_jitter_error_far_below_half_the_rtt_asymmetry() -> None:
    """2 ms + U(0, 20 ms) per leg: error < 0.5 ms, where one round trip's midpoint is off by
    up to 10 ms (half the possible asymmetry)."""
    for seed in range(5):
        est = TimesyncEstimator()
        _round_trips(est, n=100, offset_ns=-5_000_000_000, base_ns=2_000_000, jitter_ns=20_000_000, seed=seed)
        assert abs(est.offset_ns + 5e9) < 500_000, (seed, est.offset_ns + 5e9)


def test_skew_shortens_the_window_instead_of_failing() -> None:
    """200 ppm relative skew over a fast link, no tolerance: the bounds cross, old samples are
    dropped (counted), and the estimate tracks the drifting offset within 0.2 ms. With the
    default 5 ms tolerance nothing crosses and the error stays within 1 ms (skew x window / 2)."""
    est = TimesyncEstimator(tolerance_ns=0)
    t = _round_trips(est, n=300, offset_ns=1_000_000_000, skew=200e-6, base_ns=50_000, jitter_ns=100_000)
    true_now = 1_000_000_000 + 200e-6 * (t - 10**18)
    assert est.crossed > 0 and est.n_samples < 100
    assert abs(est.to_remote(t) - t - true_now) < 200_000
    est = TimesyncEstimator()
    t = _round_trips(est, n=300, offset_ns=1_000_000_000, skew=200e-6, base_ns=50_000, jitter_ns=100_000)
    assert est.crossed == 0 and abs(est.to_remote(t) - t - true_now) < 1_000_000


def test_a_clock_read_in_ticks_is_absorbed_by_the_tolerance() -> None:
    """A remote that stamps its answers up to 4 ms early (a simulator stepping in 4 ms ticks):
    with the default tolerance the window stays full and the error is below 2 ms; without it the
    bounds keep crossing and the window collapses."""
    for tol, full in ((5_000_000, True), (0, False)):
        est = TimesyncEstimator(tolerance_ns=tol)
        rng = random.Random(3)
        t = 10**18
        for _ in range(200):
            up, down = 1_000_000 + rng.randint(0, 2_000_000), 1_000_000 + rng.randint(0, 2_000_000)
            tick_lag = rng.randint(0, 4_000_000)
            est.add(t, t + up + 7_000_000_000 - tick_lag, t + up + down)
            t += 100_000_000
        assert (est.n_samples == 100) is full, (tol, est.n_samples)
        if full:
            assert abs(est.offset_ns - 7_000_000_000) < 2_000_000


def test_clock_jump_restarts_after_five_samples() -> None:
    """The autopilot reboots (its clock jumps by -20 s): 4 samples are refused, the 5th restarts."""
    est = TimesyncEstimator(min_samples=5)
    t = _round_trips(est, n=30, offset_ns=20_000_000_000)
    assert abs(est.offset_ns - 20e9) < 1
    accepted = []
    for i in range(5):
        accepted.append(
            est.add(t + i * 100_000_000, t + i * 100_000_000 + 1_000_000, t + i * 100_000_000 + 2_000_000)
        )
    assert accepted == [False, False, False, False, True] and est.resets == 1
    assert abs(est.offset_ns) < 1 and not est.converged


def test_long_round_trips_are_rejected() -> None:
    est = TimesyncEstimator(max_rtt_ns=100_000_000)
    assert not est.add(0, 5, 150_000_000) and est.rejected_rtt == 1 and est.offset_ns is None
    assert not est.add(10, 5, 5)  # negative RTT (answer before request): rejected


def test_converged_stays_when_crossing_bounds_shorten_the_window() -> None:
    """A remote clock that drifts faster than the delay slack (2000 ppm over a 50 us link)
    keeps dropping old samples, below min_samples; the samples left still pin the offset, so
    converged stays True (it used to flap, and the bridge held poses each time); reset clears it."""
    est = TimesyncEstimator(tolerance_ns=0)
    t = _round_trips(est, n=12, offset_ns=5_000_000_000, base_ns=50_000)
    assert est.converged
    t_end = _round_trips(est, n=40, offset_ns=5_000_000_000, skew=2e-3, base_ns=50_000, t0_ns=t)
    assert est.crossed > 0 and est.n_samples < est.min_samples
    assert est.converged
    drifted = 5_000_000_000 + 2e-3 * (t_end - t)
    assert abs(est.offset_ns - drifted) < 1_000_000  # follows the drift
    est.reset()
    assert not est.converged
