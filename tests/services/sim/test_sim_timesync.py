"""Timesync: the simulator stamps vision like PX4 (arrival time until TIMESYNC converged).

The autopilot clock is time since boot; the companion's is UNIX time (a ~1.7e18 ns offset,
the case of a real bridge and a real PX4). The endpoint is driven directly with explicit
arrival times (``now_us``), so a 60 s exchange costs no physics.
"""

from __future__ import annotations

import numpy as np
import pytest
from sim_helpers import Companion, make_sim

from services.sim.timesync import Timesync


def _exchange(ep, peer: Companion, t_us: int, rng: np.random.Generator, max_delay_us: int) -> int:
    """One 10 ms slot: the autopilot's due messages go out, TIMESYNC requests are answered
    by the companion after a random one-way delay each way; returns the new time."""
    out = ep.poll_outgoing(t_us)
    d1 = int(rng.integers(0, max_delay_us + 1))
    peer.clock.set_ns(peer.clock.now_ns() + d1 * 1000)  # request in flight
    peer.take(out)
    d2 = int(rng.integers(0, max_delay_us + 1))
    for b in peer.outbox:
        ep.receive(b, t_us + d1 + d2)
    peer.outbox.clear()
    peer.clock.set_ns(peer.clock.now_ns() + (10_000 - d1) * 1000)
    return t_us + 10_000


def test_unsynchronised_stamps_are_replaced_by_arrival_time_then_mapped() -> None:
    """1. Companion clock = UNIX time, autopilot clock = boot time (offset ~1.7e9 s).
    2. Before any TIMESYNC reply: an ODOMETRY stamped with the capture time is stamped
       with its ARRIVAL time (PX4 Timesync::sync_stamp, not converged).
    3. The companion answers the autopilot's 10 Hz TIMESYNC requests with up to 2 ms of
       jitter each way; after 500 samples the filter has converged.
    4. An ODOMETRY captured 30 ms before it arrives is stamped with its capture time in
       the autopilot clock, within 1 ms.
    Result: as asserted; the estimate equals boot-to-UNIX offset within 1 ms.
    """
    clock, _ap, ep = make_sim()
    peer = Companion(clock)
    rng = np.random.default_rng(5)
    t_us = 2_000_000
    capture = clock.now_ns() // 1000
    ep.receive(peer.pack(peer.odometry(np.zeros(3), np.array([1.0, 0, 0, 0]), time_usec=capture)), t_us)
    assert ep.last_vision.t_us == t_us  # arrival time, not the (UNIX) capture stamp
    while not ep.timesync.converged():
        t_us = _exchange(ep, peer, t_us, rng, 2000)
        assert t_us < 120_000_000, "no convergence in 120 s"
    assert ep.timesync.sequence == 500
    assert 49e6 <= t_us - 2_000_000 <= 60e6  # 500 samples at 10 Hz
    offset_true_us = (clock.now_ns() // 1000) - t_us  # companion minus autopilot
    assert -ep.timesync.offset_us == pytest.approx(offset_true_us, abs=1000)
    capture = clock.now_ns() // 1000 - 30_000
    ep.receive(peer.pack(peer.odometry(np.zeros(3), np.array([1.0, 0, 0, 0]), time_usec=capture)), t_us)
    assert ep.last_vision.t_us == pytest.approx(t_us - 30_000, abs=1000)


def test_timesync_answers_requests_and_issues_its_own() -> None:
    """tc1 == 0 -> answered with tc1 = autopilot now (ns), ts1 echoed; requests go out at 10 Hz."""
    clock, _ap, ep = make_sim()
    peer = Companion(clock, answer_timesync=False)
    ep.receive(peer.pack(peer.mav.timesync_encode(0, 123_456_789)), 5_000_000)
    replies = [m for m in peer.take(ep.poll_outgoing(5_000_000)) if m.get_type() == "TIMESYNC" and m.tc1 != 0]
    assert [(m.tc1, m.ts1) for m in replies] == [(5_000_000_000, 123_456_789)]
    reqs = []
    for k in range(100):
        reqs += [
            m
            for m in peer.take(ep.poll_outgoing(5_000_000 + k * 10_000))
            if m.get_type() == "TIMESYNC" and m.tc1 == 0
        ]
    assert len(reqs) == pytest.approx(10, abs=1) and all(m.ts1 > 0 for m in reqs)


def test_high_rtt_samples_rejected_and_clock_jump_resets() -> None:
    """PX4 rules: RTT >= 10 ms samples are not used; once converged, 6 consecutive samples
    more than 100 ms off reset the filter (stamps fall back to arrival time)."""
    ts = Timesync()
    ts.update(now_us=50_000, remote_ns=1_000_000_000_000, originate_ns=30_000_000)  # RTT 20 ms
    assert ts.sequence == 0 and ts.samples_rejected_rtt == 1
    off = 7_000_000  # remote = local + 7 s
    for k in range(500):
        t = 1_000_000 + k * 100_000
        ts.update(now_us=t + 1000, remote_ns=(t + 500 + off) * 1000, originate_ns=t * 1000)
    assert ts.converged() and ts.offset_us == pytest.approx(-off, abs=1)
    assert ts.sync_stamp(off + 2_000_000, now_us=99) == pytest.approx(2_000_000, abs=1)
    for k in range(6):  # the remote clock jumped by 5 s
        t = 60_000_000 + k * 100_000
        ts.update(now_us=t + 1000, remote_ns=(t + 500 + off + 5_000_000) * 1000, originate_ns=t * 1000)
    assert not ts.converged() and ts.resets == 1
    assert ts.sync_stamp(123, now_us=61_000_000) == 61_000_000
