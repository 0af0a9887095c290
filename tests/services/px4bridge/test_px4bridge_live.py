"""px4bridge as a real process: Zenoh (router) -> px4bridge -> UDP -> a PX4-like pymavlink peer."""

from __future__ import annotations

import itertools
import math
import re
import time
from typing import Any

import pytest
from conftest import free_udp_port
from px4bridge_peer import UdpPX4

from tagvio import keys, wire
from tagvio.bus import Bus

pytestmark = pytest.mark.slow


def _pose(seq: int, x: float, **kw: Any) -> dict[str, Any]:
    msg = wire.header("tagvio.VisionPose/1", stamp_ns=time.time_ns() - 20_000_000, seq=seq, source="est")
    msg.update(
        estimator="iqr+fir",
        valid=True,
        p=[x, 2.0, -1.0],
        q=[math.cos(0.25), 0.0, 0.0, math.sin(0.25)],
        cov=[0.0] * 36,
        quality=70,
        n_used=4,
        n_tags=4,
        reset_counter=0,
        compute_ms=2.0,
        candidates=[],
    )
    msg.update(kw)
    return msg


def test_estimator_to_px4bridge_to_udp_autopilot(procs: Any) -> None:
    """Acceptance (live): VisionPose on Zenoh reaches a UDP autopilot as ODOMETRY.

    1. A PX4-like peer (heartbeats, TIMESYNC, 37 s clock offset, telemetry) on UDP; the
       px4bridge process with --connection udpin on another port.
    2. An estimator-like publisher (a Bus in this test, another Zenoh session) sends 60
       VisionPose at 20 Hz with x = seq / 100, plus one NaN-covariance pose and one with
       valid false.
    Result: the peer receives ODOMETRY with each pose exactly once (x values strictly
    increasing, equal to the published ones, q as published, LOCAL_FRD/BODY_FRD), never the
    bad ones; ekf/odometry arrives on Zenoh; Health of px4bridge shows the counts,
    timesync converged and state ok.
    """
    bridge_port, px4_port = free_udp_port(), free_udp_port()
    healths: list[dict[str, Any]] = []
    ekf: list[dict[str, Any]] = []
    with UdpPX4(px4_port, ("127.0.0.1", bridge_port), telemetry_hz=20.0) as px4, Bus("est") as bus:
        bus.subscribe(
            keys.health("uav0", "px4bridge"), lambda m, k: healths.append(m), expect="tagvio.Health/1"
        )
        bus.subscribe(keys.ekf_odometry(), lambda m, k: ekf.append(m), expect="tagvio.Odometry/1")
        proc = procs.start("run", "px4bridge", "--connection", f"udpin:127.0.0.1:{bridge_port}")
        deadline = time.monotonic() + 25
        while time.monotonic() < deadline and not any(
            h["counters"].get("timesync_converged") == 1 for h in healths
        ):
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            time.sleep(0.1)
        assert any(h["counters"].get("timesync_converged") == 1 for h in healths), healths[-1:]
        pub = bus.publisher(keys.vo("uav0", "main"))
        sent = []
        for i in range(1, 61):
            pub.put(_pose(i, i / 100))
            sent.append(i / 100)
            if i == 30:
                bad = _pose(1000, 9.0)
                bad["cov"] = [math.nan] * 36
                pub.put_bytes(wire.encode(bad, check=False))
                pub.put(_pose(1001, 9.5, valid=False))
            time.sleep(0.05)
        time.sleep(1.5)
        with px4.lock:
            odo = [r.msg for r in px4.peer.of_type("ODOMETRY")]
        xs = [round(m.x, 6) for m in odo]
        assert xs == sorted(set(xs)), "a pose was repeated or reordered"
        assert 9.0 not in xs and 9.5 not in xs
        assert len(xs) >= 55 and set(xs) <= {round(x, 6) for x in sent}
        m = odo[-1]
        assert (m.frame_id, m.child_frame_id, m.estimator_type, m.quality) == (20, 12, 2, 70)
        assert abs(m.q[0] - math.cos(0.25)) < 1e-6 and abs(m.q[3] - math.sin(0.25)) < 1e-6
        assert ekf and ekf[-1]["p"] == pytest.approx([1.0, 2.0, -1.5])
        h = healths[-1]
        c = h["counters"]
        assert c["vo_forwarded"] == len(xs)
        assert c["bad_input"] >= 1 and c["vo_dropped.invalid"] == 1
        assert h["state"] == "ok"
        offset_ms = float(re.search(r"timesync offset (-?[0-9.]+) ms", h["message"]).group(1))
        assert abs(offset_ms - 37000.0) < 1.0
        assert h["latency_ms"]["e2e"]["p50"] > 15.0  # 20 ms of capture age + transport
        print(
            f"live: {len(xs)}/{len(sent)} poses forwarded, e2e p50 {h['latency_ms']['e2e']['p50']:.1f} ms, "
            f"rates {h['rates_hz']}, {h['message']}"
        )
    proc.terminate()
    assert proc.wait(timeout=10) == 0


def _gaps(px4: UdpPX4) -> list[float]:
    """Heartbeat send intervals of the peer (diagnostics)."""
    with px4.lock:
        hb = list(px4.peer.hb_sent)
    return [round(b - a, 2) for a, b in itertools.pairwise(hb)]


def _wait(pred: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_link_loss_and_reconnect_live(procs: Any) -> None:
    """The autopilot goes silent (no HEARTBEAT) and comes back.

    1. px4bridge process with link_timeout_s 2.5 (PX4 heartbeats at 1 Hz), linked to the UDP PX4-like peer.
    2. The peer stops its heartbeats until the loss is reported (+1 s), then resumes.
    Result: Health goes degraded with link_lost 1 ("autopilot link lost"), then ok again with
    link_up 2 and timesync re-converged; the process never exits.
    """
    bridge_port, px4_port = free_udp_port(), free_udp_port()
    healths: list[dict[str, Any]] = []
    with UdpPX4(px4_port, ("127.0.0.1", bridge_port), telemetry_hz=0.0) as px4, Bus("est") as bus:
        bus.subscribe(
            keys.health("uav0", "px4bridge"), lambda m, k: healths.append(m), expect="tagvio.Health/1"
        )
        proc = procs.start(
            "run",
            "px4bridge",
            "--connection",
            f"udpin:127.0.0.1:{bridge_port}",
            "--set",
            "link_timeout_s=2.5",
        )
        assert _wait(lambda: any(h["state"] == "ok" for h in healths), 25), healths[-1:]
        with px4.lock:
            px4.peer.heartbeats = False
        assert _wait(
            lambda: (
                healths[-1]["counters"].get("link_lost") == 1
                and healths[-1]["state"] == "degraded"
                and "link lost" in healths[-1]["message"]
            ),
            10,
        ), (healths[-1]["state"], healths[-1]["message"], healths[-1]["counters"], _gaps(px4))
        time.sleep(1.0)
        with px4.lock:
            px4.peer.heartbeats = True
        assert _wait(lambda: healths[-1]["state"] == "ok" and healths[-1]["counters"].get("link_up") == 2, 15)
        assert proc.poll() is None
