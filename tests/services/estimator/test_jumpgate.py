"""The jump gate: jumps are held until confirmed, outliers never leave, gaps re-initialise."""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.jumpgate import JumpGate

Q0 = np.array([1.0, 0.0, 0.0, 0.0])
MS = 1_000_000
T1, T2, T3, T4, T5 = ({7}, {7, 8}, {7, 8, 9}, {7, 8, 9, 10}, {7, 8, 9, 10, 11})  # inlier tag ids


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


def test_the_prior_follows_the_track_velocity() -> None:
    """A track moving 0.2 m per 33 ms frame (6 m/s): the plain last-pose gate would hold the
    third frame (0.4 m from the second); the velocity prior expects it there. After a gap of
    3 frames the extrapolation still finds it (0.8 m from the last accepted pose)."""
    g = gate()
    assert run(g, [0.0, 0.2, 0.4, 0.6]) == ["track"] * 4
    assert g.check(7 * 33 * MS, p(1.4), Q0) == "track"


def test_a_jump_on_too_few_tags_never_confirms_while_the_track_lives() -> None:
    """min_tags 3: a far pose seen on 1 or 2 tags is held for as long as the track is alive
    (2 frames would confirm it otherwise), one on 3 tags confirms on its second frame."""
    g = JumpGate(gate_m=0.3, gate_rad=0.5, max_age_s=0.5, confirm=2, min_tags=3)
    assert g.check(0, p(0.0), Q0, tags=T5) == "track"
    assert [g.check(k * 33 * MS, p(25.0), Q0, tags=T2) for k in (1, 2, 3, 4)] == ["held"] * 4
    assert g.check(5 * 33 * MS, p(0.0), Q0, tags=T5) == "track"
    assert [g.check(k * 33 * MS, p(3.0), Q0, tags=T3) for k in (6, 7)] == ["held", "reset"]


def _odom(stamp_ns: int, x: float, vx: float = 0.0) -> dict:
    return {"stamp_ns": stamp_ns, "p": [x, 0.0, -1.0], "q": list(Q0), "v": [vx, 0.0, 0.0]}


def test_the_ekf_is_the_prior_only_once_it_agreed_with_the_track() -> None:
    """An EKF that has not fused vision (at the origin while vision says x = 2) is not trusted:
    vision keeps its track. Once the EKF agrees with an accepted pose it is the prior, with
    its velocity: after a 0.4 s gap it predicts x = 2.4 and a pose there is no jump."""
    g = gate()
    assert g.check(0, p(2.0), Q0, ekf=_odom(0, 0.0)) == "track"
    assert g.prior(33 * MS, _odom(33 * MS, 0.0)).source == "track"
    assert g.check(33 * MS, p(2.0), Q0, ekf=_odom(33 * MS, 2.0, vx=1.0)) == "track"
    prior = g.prior(433 * MS, _odom(33 * MS, 2.0, vx=1.0))
    assert prior.source == "ekf" and prior.poses[0][1][0] == pytest.approx(2.4)
    assert g.check(433 * MS, p(2.4), Q0, ekf=_odom(33 * MS, 2.0, vx=1.0)) == "track"


def test_a_trusted_ekf_outlives_the_track_as_the_prior() -> None:
    """Track and EKF agree at x = 0; then no accepted pose for 1 s (only a lone tag 25 m off):
    the EKF (fresh, x = 0) still holds it, and a pose on the EKF is accepted (a reset: the
    track had expired). 3 s after the last accepted pose a lone tag starts the track again after one more frame that agrees."""
    g = JumpGate(gate_m=0.3, gate_rad=0.5, max_age_s=0.5, confirm=2, min_tags=3, ekf_max_age_s=3.0)
    assert g.check(0, p(0.0), Q0, tags=T4, ekf=_odom(0, 0.0)) == "track"
    lone = [g.check(k * 100 * MS, p(25.0), Q0, tags=T1, ekf=_odom(k * 100 * MS, 0.0)) for k in range(1, 11)]
    assert lone == ["held"] * 10
    assert g.check(1100 * MS, p(0.05), Q0, tags=T1, ekf=_odom(1100 * MS, 0.0)) == "reset"
    # 3 s later there is no prior: the lone tag needs a second frame that agrees (consensus)
    assert g.check(4200 * MS, p(25.0), Q0, tags=T1, ekf=_odom(4200 * MS, 0.0)) == "consensus"
    assert g.check(4233 * MS, p(25.0), Q0, tags=T1, ekf=_odom(4233 * MS, 0.0)) == "reset"


def test_start_up_needs_consensus_among_the_tags_in_view() -> None:
    """No prior yet (min_tags 3): 3 tags start the track at once; 2 that agree with none
    against start it too; a lone tag waits one more frame that agrees. A lone tag that
    another tag contradicts (a moved tag beside a good one) starts nothing however long it
    is seen; two tags against one win on their first frame (the moved tag is outvoted)."""

    def fresh() -> JumpGate:
        return JumpGate(gate_m=0.3, gate_rad=0.5, max_age_s=0.5, confirm=2, min_tags=3)

    assert fresh().check(0, p(0.0), Q0, tags=T3) == "track"
    assert fresh().check(0, p(0.0), Q0, tags=T2) == "track"
    g = fresh()
    assert [g.check(k * 33 * MS, p(0.0), Q0, tags=T1) for k in range(3)] == ["consensus", "track", "track"]
    g = fresh()
    wrong = [g.check(k * 33 * MS, p(25.0), Q0, tags={2}, against={0}) for k in range(10)]
    assert wrong == ["consensus"] * 10 and g.reset_counter == 0
    assert g.check(10 * 33 * MS, p(0.0), Q0, tags={0, 1}, against={2}) == "track"
    g = fresh()  # the lone tag's own frames do not add up against another tag
    assert g.check(0, p(25.0), Q0, tags={2}) == "consensus"
    assert g.check(33 * MS, p(25.0), Q0, tags={2}, against={1}) == "consensus"
    assert g.check(66 * MS, p(25.0), Q0, tags={2}) == "consensus"
    # frames that do not agree (beyond the gate), or too far apart in time, do not add up
    g = fresh()
    assert [g.check(k * 33 * MS, p(k * 1.0), Q0, tags=T1) for k in range(3)] == ["consensus"] * 3
    assert [g.check(k * 600 * MS, p(0.0), Q0, tags=T1) for k in range(3)] == ["consensus"] * 3


def test_without_counted_tags_or_with_the_gate_off_there_is_no_start_up_rule() -> None:
    """The thesis methods pass no tags; --independent turns the gate off: a lone pose is accepted."""
    assert gate().check(0, p(0.0), Q0) == "track"
    off = JumpGate(gate_m=0.0, gate_rad=0.0, max_age_s=0.5, confirm=2, min_tags=3)
    assert off.check(0, p(0.0), Q0, tags={2}, against={0, 1}) == "track"
