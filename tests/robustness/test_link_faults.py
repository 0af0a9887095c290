"""MAVLink link faults between the px4bridge core and the simulator's real autopilot, in memory.

BridgeCore (services/px4bridge) and the sim's MavlinkEndpoint + Autopilot (services/sim)
exchange their real MAVLink bytes over two faulty one-way links on one SimClock
(deterministic, seeded). Faults: the link cut for 6 s and restored, 20 % loss each way,
reordering (60 ms of jitter against 40 ms between poses), a step of the companion's wall
clock (+2 s, -6 s, an NTP step), and the bridge restarted (a new BridgeCore) against the
running, timesync-converged autopilot. Each test prints its measured numbers (README table).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from services.px4bridge.config import Config
from services.px4bridge.core import BridgeCore
from services.sim.config import Config as SimConfig
from tagvio.clock import SimClock

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services" / "px4bridge"))
from px4bridge_peer import Link, SimLockstep

POSE_EVERY = 10  # steps of 4 ms: 25 Hz vision


@dataclass
class FaultLink(Link):
    """A Link that can be cut (everything sent while cut is lost)."""

    cut: bool = False
    delivered: list[bytes] | None = None

    def send(self, packets: list[bytes]) -> None:
        """Put packets on the link now, unless it is cut."""
        if not self.cut:
            super().send(packets)

    def due(self) -> list[bytes]:
        """Packets due now, in delivery order (also kept in ``delivered`` when it is a list)."""
        out = super().due()
        if self.delivered is not None:
            self.delivered.extend(out)
        return out


class JumpClock:
    """The companion's clock: the lockstep clock plus a settable step (wall time only)."""

    def __init__(self, base: SimClock) -> None:
        self.base = base
        self.step_ns = 0

    def now_ns(self) -> int:
        """Wall time with the step applied."""
        return self.base.now_ns() + self.step_ns

    def monotonic(self) -> float:
        """Monotonic time never jumps."""
        return self.base.monotonic()


def _odometry(packets: list[bytes]) -> list[Any]:
    parser = mavlink.MAVLink(None)
    return [m for p in packets for m in parser.parse_buffer(p) or [] if m.get_type() == "ODOMETRY"]


class Flight:
    """SimLockstep with fault links, vision from truth at 25 Hz, per-pose bookkeeping."""

    def __init__(
        self, *, jitter_s: float = 0.0, drop: float = 0.0, seed: int = 3, jump: bool = False
    ) -> None:
        self.ls = SimLockstep(sim_config=SimConfig(timesync_convergence_window=50))
        ls = self.ls
        ls.up = FaultLink(ls.clock, 0.001, jitter_s, seed=seed, drop=drop)
        ls.down = FaultLink(ls.clock, 0.001, jitter_s, seed=seed + 1000, drop=drop)
        self.wall = JumpClock(ls.clock)
        if jump:
            ls.core = BridgeCore(Config(), self.wall)
        self.k = 0
        # per pose: (true capture time ns, stamp put in the VisionPose, ODOMETRY time_usec or None)
        self.poses: list[tuple[int, int, int | None]] = []
        self.fused_t_us: list[tuple[int, int]] = []  # (lockstep ns when seen, sample t_us)

    def every(self, ls: SimLockstep) -> None:
        """Send one pose every POSE_EVERY steps; note new vision samples the sim accepted."""
        self.k += 1
        if self.k % POSE_EVERY == 0:
            true_ns = ls.clock.now_ns() - 20_000_000  # captured 20 ms ago
            stamp = true_ns + self.wall.step_ns
            out = ls.core.on_vision_pose(ls.truth_pose(self.k, stamp))
            odo = _odometry(out)
            self.poses.append((true_ns, stamp, odo[0].time_usec if odo else None))
            ls.to_autopilot(out)
        lv = ls.ep.last_vision
        if lv is not None and (not self.fused_t_us or self.fused_t_us[-1][1] != lv.t_us):
            self.fused_t_us.append((ls.clock.now_ns(), lv.t_us))

    def fused(self) -> int:
        """Vision samples the sim's EKF took (fused, or reset to at the start of fusion)."""
        c = self.ls.ap.ekf.counters
        return c.ev_fused + c.ev_resets

    def run(self, seconds: float) -> None:
        """Advance the lockstep."""
        self.ls.run(seconds, every=self.every)

    def stamp_err_us(self, i: int) -> float | None:
        """time_usec of pose i minus its true capture time in the autopilot clock (us)."""
        true_ns, _, t_us = self.poses[i]
        return None if t_us is None else t_us - self.ls.ap_us_of(true_ns)


@pytest.mark.slow
def test_link_down_and_up() -> None:
    """Cut both directions for 5 s, then restore.

    Expected: the bridge declares the link lost after link_timeout_s (3 s) and then drops every
    pose (no_autopilot) instead of queueing it; nothing stale is sent after the link comes
    back; the sim's EKF loses aiding (EKF2_NOAID_TOUT 5 s after the last fused sample);
    after the restore the bridge re-binds on the next HEARTBEAT, ODOMETRY flows again and the
    sim fuses it; timesync re-converges.
    """
    f = Flight()
    ls = f.ls
    f.run(8.0)
    assert ls.core.status()["timesync_converged"] and ls.ap.ekf_state()["aided"]
    t_cut = ls.clock.now_ns()
    n_cut = len(f.poses)
    ls.up.cut = ls.down.cut = True
    lost_at = None
    aided_lost_at = None
    for _ in range(round(6.0 / 0.1)):
        f.run(0.1)
        if lost_at is None and not ls.core.link_up:
            lost_at = ls.clock.now_ns()
        if aided_lost_at is None and not ls.ap.ekf_state()["aided"]:
            aided_lost_at = ls.clock.now_ns()
    assert lost_at is not None
    assert aided_lost_at is not None, "the sim's EKF kept claiming vision aiding without vision"
    assert not ls.ap.ekf_state()["pos_valid"]
    sent_while_down = [p for p in f.poses[n_cut:] if p[2] is not None]
    dropped = ls.core.stats.counter("vo_dropped.no_autopilot")
    t_up = ls.clock.now_ns()
    n_up = len(f.poses)
    ls.up.cut = ls.down.cut = False
    first_odo = first_fused = conv_at = None
    fused0 = f.fused()
    for _ in range(round(3.0 / 0.02)):
        f.run(0.02)
        if first_odo is None and any(p[2] is not None for p in f.poses[n_up:]):
            first_odo = ls.clock.now_ns()
        if first_fused is None and f.fused() > fused0:
            first_fused = ls.clock.now_ns()
        if conv_at is None and ls.core.status()["timesync_converged"]:
            conv_at = ls.clock.now_ns()
    assert first_odo is not None and first_fused is not None and conv_at is not None
    # nothing from before the restore was sent afterwards: every ODOMETRY after the restore
    # carries a capture time after the restore minus its 20 ms capture delay
    after = [p for p in f.poses[n_up:] if p[2] is not None]
    assert all(p[0] >= t_up - 20_000_000 for p in after)
    assert ls.ap.ekf_state()["aided"] and ls.ap.ekf_state()["pos_valid"]
    errs = [
        e for i in range(len(f.poses)) if (e := f.stamp_err_us(i)) is not None and f.poses[i][0] > conv_at
    ]
    assert max(abs(e) for e in errs) < 1000
    # not one pose went out mis-stamped after the restore: the bridge held them until timesync
    # had converged again (a UNIX stamp is off by the offset the sim still holds)
    errs_up = [e for i in range(n_up, len(f.poses)) if (e := f.stamp_err_us(i)) is not None]
    mis = sum(1 for e in errs_up if abs(e) > 1000)
    assert errs_up and mis == 0
    held = ls.core.stats.counter("vo_dropped.unsynced")
    ms = lambda t: (t - t_cut) / 1e6  # noqa: E731
    print(
        f"\nlink down: link_lost after {ms(lost_at):.0f} ms; poses sent into the dead link before that "
        f"{len(sent_while_down)} (of {len(f.poses[n_cut:n_up])}); sim EKF unaided after {ms(aided_lost_at):.0f} ms; "
        f"after restore: first ODOMETRY {(first_odo - t_up) / 1e6:.0f} ms, first fused "
        f"{(first_fused - t_up) / 1e6:.0f} ms, timesync converged {(conv_at - t_up) / 1e6:.0f} ms; "
        f"stamp err after reconvergence max {max(abs(e) for e in errs):.0f} us; dropped no_autopilot {dropped}, "
        f"held until timesync converged {held}, sent mis-stamped after the restore {mis}"
    )


@pytest.mark.slow
def test_twenty_percent_loss_each_way() -> None:
    """20 % of the packets lost in both directions for 12 s.

    Expected: no crash, timesync converges anyway (it needs only round trips that made it),
    stamps stay within 1 ms, the sim keeps vision aiding; measured: the fraction of poses
    fused and the number of link-lost events (3 heartbeats in a row lost: 0.8 % per second).
    """
    f = Flight(drop=0.2, seed=11)
    ls = f.ls
    f.run(12.0)
    st = ls.core.status()
    assert st["timesync_converged"]
    assert ls.ap.ekf_state()["aided"] and ls.ap.ekf_state()["pos_valid"]
    late = [i for i in range(len(f.poses)) if f.poses[i][0] > ls.clock.now_ns() - 5_000_000_000]
    errs = [e for i in late if (e := f.stamp_err_us(i)) is not None]
    assert errs and max(abs(e) for e in errs) < 1000
    sent = sum(1 for p in f.poses if p[2] is not None)
    fused = len(f.fused_t_us)
    # an EKF is never fed more than was sent, and at 20 % loss at least 2/3 arrives
    assert fused <= sent and fused > 0.66 * sent
    print(
        f"\n20 % loss: {len(f.poses)} poses, sent {sent}, fused by the sim {fused} "
        f"({100 * fused / sent:.1f} %); link_lost {ls.core.stats.counter('link_lost')}; "
        f"stamp err (last 5 s) max {max(abs(e) for e in errs):.0f} us"
    )


@pytest.mark.slow
def test_reordering() -> None:
    """60 ms of uniform jitter per packet against 40 ms between poses: ODOMETRY arrives out of order.

    Expected: the bridge's timesync (a minimum filter) still maps stamps within 1 ms; the sim
    (PX4's rules: its own timesync takes only RTT < 10 ms samples, so at this jitter it stays
    unconverged and stamps vision by ARRIVAL) fuses in arrival order, its fused sample times
    strictly increasing (EKF2 drops anything older than a fused sample: ev_out_of_order);
    vision aiding holds. Measured: inversions in the delivered ODOMETRY order.
    """
    f = Flight(jitter_s=0.060, seed=5)
    ls = f.ls
    ls.up.delivered = []
    f.run(12.0)
    assert ls.core.status()["timesync_converged"]
    t_fused = [t for _, t in f.fused_t_us]
    assert all(b > a for a, b in pairwise(t_fused))
    arrived = [m.time_usec for m in _odometry(ls.up.delivered)]
    inversions = sum(1 for a, b in pairwise(arrived) if b < a)
    assert inversions > 0, "the jitter did not reorder anything: the test would not test reordering"
    late = [i for i in range(len(f.poses)) if f.poses[i][0] > ls.clock.now_ns() - 6_000_000_000]
    errs = [e for i in late if (e := f.stamp_err_us(i)) is not None]
    assert max(abs(e) for e in errs) < 1000
    assert ls.ap.ekf_state()["aided"] and ls.ap.ekf_state()["pos_valid"]
    print(
        f"\nreordering: {len(arrived)} ODOMETRY delivered, {inversions} arrived after a newer one; "
        f"fused {len(t_fused)}, rejected out of order {ls.ap.ekf.counters.ev_out_of_order}; "
        f"sim timesync converged {ls.ep.timesync.converged()}; bridge stamp err (last 6 s) max "
        f"{max(abs(e) for e in errs):.0f} us"
    )


def _jump(step_s: float) -> tuple[float, int, int, float]:
    f = Flight(jump=True, seed=7)
    ls = f.ls
    f.run(8.0)
    assert ls.core.status()["timesync_converged"]
    n0 = len(f.poses)
    c0 = dict(ls.ap.ekf.counters.__dict__)
    t_jump = ls.clock.now_ns()
    f.wall.step_ns = round(step_s * 1e9)
    f.run(4.0)
    after = range(n0, len(f.poses))
    bad = [i for i in after if (e := f.stamp_err_us(i)) is not None and abs(e) > 10_000]
    sent = [i for i in after if f.poses[i][2] is not None]
    good_again = None
    for i in after:  # first pose after which every sent pose is within 1 ms
        tail = [f.stamp_err_us(j) for j in range(i, len(f.poses))]
        if all(e is None or abs(e) < 1000 for e in tail) and f.poses[i][2] is not None:
            good_again = (f.poses[i][0] - t_jump) / 1e9
            break
    assert good_again is not None, "stamps never recovered after the clock step"
    assert ls.ap.ekf_state()["aided"]
    c1 = ls.ap.ekf.counters.__dict__
    rejected = sum(
        c1[k] - c0[k] for k in ("ev_too_old", "ev_future_dropped", "ev_out_of_order", "ev_rejected_gate")
    )
    return good_again, len(bad), len(after) - len(sent), rejected


@pytest.mark.slow
def test_clock_jump_forward_and_back() -> None:
    """The companion's wall clock steps by +2 s and (another run) -6 s; capture stamps step with it.

    Expected: the bridge sees its wall clock step at once (wall - monotonic moved), restarts
    timesync, holds poses while it re-converges at the burst rate, so none is sent
    mis-stamped; measured: how long until ODOMETRY flows with right stamps, how many poses
    were sent mis-stamped (> 10 ms) or dropped; the sim keeps aiding.
    """
    res = {s: _jump(s) for s in (2.0, -6.0)}
    for s, (good, bad, dropped, rejected) in res.items():
        print(
            f"\nclock step {s:+.0f} s: stamps right again {good * 1e3:.0f} ms after the step; "
            f"mis-stamped poses sent {bad}, poses dropped {dropped}, sim rejected {rejected}"
        )
        assert good < 0.3 and bad == 0 and rejected == 0


@pytest.mark.slow
def test_bridge_restart_against_a_converged_autopilot() -> None:
    """kill -9 + restart of the bridge, in memory: a new BridgeCore after 0.3 s of silence.

    The sim's own timesync is converged on the old bridge's answers, which presented the
    autopilot clock (time_domain autopilot), so it maps whatever the new bridge stamps with an
    offset of ~0: a UNIX-stamped pose is 1.7e9 s off. Expected: the new bridge binds on the
    first autopilot telemetry (no wait for the 1 Hz HEARTBEAT), converges at the burst rate,
    sends no pose before that (held, vo_dropped.unsynced) and none mis-stamped, and the sim
    fuses its first pose shortly after; measured: those times from the restart.
    """
    f = Flight(seed=9)
    ls = f.ls
    f.run(8.0)
    assert ls.core.status()["timesync_converged"] and ls.ep.timesync.converged()
    assert ls.ap.ekf_state()["aided"]
    ls.up.cut = ls.down.cut = True  # the old process is dead: nothing in, nothing out
    f.run(0.3)
    n0 = len(f.poses)
    ls.core = BridgeCore(Config(), ls.clock)  # the restarted process: it starts knowing nothing
    ls.up.cut = ls.down.cut = False
    fused0 = f.fused()
    t0 = ls.clock.now_ns()
    bound_at = conv_at = first_odo = first_fused = None
    for _ in range(round(2.5 / 0.004)):
        f.run(0.004)
        t = (ls.clock.now_ns() - t0) / 1e9
        if bound_at is None and ls.core.link_up:
            bound_at = t
        if conv_at is None and ls.core.status()["timesync_converged"]:
            conv_at = t
        if first_odo is None and any(p[2] is not None for p in f.poses[n0:]):
            first_odo = t
        if first_fused is None and f.fused() > fused0:
            first_fused = t
    assert bound_at is not None and conv_at is not None and first_odo is not None and first_fused is not None
    assert ls.core.stats.counter("telemetry_bind") == 1
    errs = [e for i in range(n0, len(f.poses)) if (e := f.stamp_err_us(i)) is not None]
    mis = sum(1 for e in errs if abs(e) > 1000)
    assert bound_at <= 0.03  # a 50 Hz stream (ATTITUDE_QUATERNION, HIGHRES_IMU) + 1 ms link
    assert conv_at <= 0.15  # 10 samples at 100 Hz
    assert mis == 0 and ls.core.stats.counter("vo_sent_unsynced") == 0
    assert first_fused <= 0.25
    assert ls.ap.ekf_state()["aided"] and ls.ap.ekf_state()["pos_valid"]
    print(
        f"\nbridge restart: bound {bound_at * 1e3:.0f} ms, timesync converged {conv_at * 1e3:.0f} ms, "
        f"first ODOMETRY {first_odo * 1e3:.0f} ms, first fused by the sim {first_fused * 1e3:.0f} ms after the "
        f"restart; held {ls.core.stats.counter('vo_dropped.unsynced')}, sent {len(errs)}, mis-stamped {mis}"
    )
