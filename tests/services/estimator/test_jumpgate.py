"""The jump gate: jumps are held until confirmed, outliers never leave, gaps re-initialise."""

from __future__ import annotations

import numpy as np

from services.estimator.jumpgate import JumpGate

Q0 = np.array([1.0, 0.0, 0.0, 0.0])
MS = 1_000_000


def gate(confirm: int = 2) -> JumpGate:
    return JumpGate(gate_m=0.3, gate_rad=0.5, max_age_s=0.5, confirm=confirm)


def p(x: float) -> np.ndarray:
    return np.array([x, 0.0, -1.0])


def run(g: JumpGate, xs: list[float], dt_ms: int = 33) -> list[str]:
    return [g.check(k * dt_ms * MS, p(x), Q0) for k, x in enumerate(xs)]


def test_a_lone_outlier_is_held_and_dropped_without_a_reset() -> None:
    g = gate()
    assert run(g, [0.0, 0.01, 2.0, 0.02, 0.03]) == ["track", "track", "held", "track", "track"]
    assert g.reset_counter == 0 and g.rejected == 1


def test_a_real_jump_is_published_on_its_second_frame_with_a_reset() -> None:
    g = gate()
    assert run(g, [0.0, 0.01, 2.0, 2.01, 2.02]) == ["track", "track", "held", "reset", "track"]
    assert g.reset_counter == 1


def test_two_outliers_that_disagree_confirm_nothing() -> None:
    """Each held frame must agree with the one before it: 2.0 then 5.0 is not a confirmation."""
    g = gate()
    assert run(g, [0.0, 2.0, 5.0, 0.02]) == ["track", "held", "held", "track"]
    assert g.reset_counter == 0


def test_rotation_jump_is_gated_like_a_position_jump() -> None:
    g = gate()
    q_flip = np.array([np.cos(0.5), 0.0, 0.0, np.sin(0.5)])  # 1 rad about z
    assert g.check(0, p(0.0), Q0) == "track"
    assert g.check(33 * MS, p(0.0), q_flip) == "held"
    assert g.check(66 * MS, p(0.0), q_flip) == "reset"


def test_gap_reinitialises_at_once_and_counts_a_reset() -> None:
    """After max_age_s without an accepted pose nothing contradicts the new one; the very first pose is no reset."""
    g = gate()
    assert g.check(0, p(0.0), Q0) == "track"
    assert g.check(600 * MS, p(3.0), Q0) == "reset"
    g.forget()
    assert g.check(633 * MS, p(9.0), Q0) == "reset"
    assert g.reset_counter == 2


def test_holding_is_bounded_by_max_age() -> None:
    """A track that was itself wrong cannot hold the truth back for longer than max_age_s."""
    g = gate(confirm=100)
    xs = [0.0] + [2.0] * 20  # 20 frames at 33 ms: 0.66 s
    verdicts = run(g, xs)
    first_ok = verdicts.index("reset")
    assert all(v == "held" for v in verdicts[1:first_ok])
    assert first_ok * 33 > 500 and (first_ok - 1) * 33 <= 500


def test_confirm_one_is_the_old_behaviour() -> None:
    assert run(gate(confirm=1), [0.0, 2.0, 2.01]) == ["track", "reset", "track"]


def test_disabled_gate_never_holds() -> None:
    g = JumpGate(gate_m=0.0, gate_rad=0.0, max_age_s=0.5, confirm=2)
    assert run(g, [0.0, 5.0, -5.0]) == ["track", "track", "track"]
