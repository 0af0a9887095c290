"""Against real PX4 v1.17 SITL (PX4_SITL_DIR, or ../shared/px4-sitl beside the clone); skipped without it.

``tagvio px4 params`` against PX4's own parameter protocol; short hover flights through the
whole live stack (camera from SIH's truth, detector, multitag, px4bridge, offboard) with the
estimator, then the offboard service killed mid-flight; the bridge core alone against PX4 for
reset_counter and restarts. Each checked in PX4's own ULog; about 1 min per PX4 run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from apps.px4sitl import GCS_REMOTE_PORT, Px4Sitl, find_sitl_dir

SITL = find_sitl_dir()
if SITL is None:
    pytest.skip(
        "PX4 SITL tests skipped: set PX4_SITL_DIR (a dir with bin/px4 and etc/) or put it at ../shared/px4-sitl",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
PARAMS = REPO / "configs" / "px4" / "qr01-sih.params"

pytestmark = pytest.mark.slow
NAV_OFFBOARD, NAV_DESCEND, NAV_LAND = 14, 12, 18


def test_px4_params_sets_reads_back_and_diffs(tmp_path: Path) -> None:
    """PARAM_SET over MAVLink to PX4, read back, diff.

    Steps: boot PX4 SITL with PX4's defaults; write a file with two EKF2 parameters off their
    defaults (INT32 EKF2_EV_CTRL 11, REAL32 EKF2_EVP_NOISE 0.005), one at its default
    (EKF2_EV_DELAY 0) and one PX4 does not have; ``apply_params`` over PX4's GCS link.
    Result: the two are ``set`` and PX4's shell shows the new values, the default one ``ok``,
    the unknown one ``missing``; a second pass finds everything ``ok`` but the missing one.
    """
    from apps.px4cli import ParamLink, apply_params
    from tagvio.px4params import Param

    wanted = [
        Param("EKF2_EV_CTRL", 11, 6),
        Param("EKF2_EVP_NOISE", 0.005, 9),
        Param("EKF2_EV_DELAY", 0.0, 9),
        Param("TAGVIO_NO_SUCH", 1, 6),
    ]
    sitl = Px4Sitl([], workdir=tmp_path / "px4")
    sitl.start()
    try:
        link = ParamLink(f"udpin:127.0.0.1:{GCS_REMOTE_PORT}", timeout=20.0)
        try:
            rows = {r["name"]: r for r in apply_params(link, wanted, retries=3, dry_run=False)}
            again = {r["name"]: r["status"] for r in apply_params(link, wanted, retries=2, dry_run=True)}
        finally:
            link.close()
        shown = sitl.param("EKF2_EV_CTRL"), sitl.param("EKF2_EVP_NOISE")
    finally:
        sitl.stop()
    assert rows["EKF2_EV_CTRL"]["status"] == "set" and rows["EKF2_EV_CTRL"]["before"] == "0"
    assert rows["EKF2_EVP_NOISE"]["status"] == "set" and rows["EKF2_EVP_NOISE"]["after"] == "0.005"
    assert rows["EKF2_EV_DELAY"]["status"] == "ok"
    assert rows["TAGVIO_NO_SUCH"]["status"] == "missing"
    assert again == {
        "EKF2_EV_CTRL": "ok",
        "EKF2_EVP_NOISE": "ok",
        "EKF2_EV_DELAY": "ok",
        "TAGVIO_NO_SUCH": "missing",
    }
    assert shown[0] == "11" and float(shown[1]) == pytest.approx(0.005)


def test_hover_on_px4_then_vision_loss_failsafe(tmp_path: Path) -> None:
    """A short hover on PX4 SITL through the real stack; then kill -9 of the estimator: PX4 fails safe.

    Steps: ``run_live`` of configs/scenarios/qr01-px4-hover.yaml with the px4-sitl backend
    (configs/px4/qr01-sih.params applied at boot): camera from SIH's truth, detector,
    multitag, px4bridge, offboard take-off to 0.8 m; at t = 10 s the estimator is killed and
    not restarted. Read metrics.json and PX4's own view from its ULog.
    Result: PX4 booted with our parameters, EKF2 fused the vision (cs_ev_pos on, > 100 EV
    samples fused, at most a few rejected), the vehicle flew in OFFBOARD with the EKF within
    40 cm RMSE of SIH's truth (it did not diverge; measured 3.5-7 cm quiet, 24 cm at load
    average 6), and after the last vision
    sample PX4 declared a failsafe within 0.2-5 s (measured 2.55 s with EKF2_NOAID_TOUT 3 s:
    2 s of dead reckoning) and switched from OFFBOARD to DESCEND (vision was its only
    position and height); PX4 was shut down with the flight.
    """
    from apps.experiment.live import run_live
    from apps.experiment.scenario import load_scenario

    out = tmp_path / "flight"
    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-px4-hover.yaml")
    m = run_live(scn, out, autopilot="px4-sitl")
    assert "EKF2_EV_CTRL\t11" in (out / "px4.params").read_text()
    px4 = m["px4"]
    assert px4["ev_pos"]["fused"] > 100 and px4["ev_pos"]["rejected"] <= 10, px4["ev_pos"]
    assert px4["aiding_s"]["cs_ev_pos"], px4["aiding_s"]
    # how well it flies is the acceptance flights' matter (README); here: it did not diverge
    # (measured 3.5-7 cm quiet, 24 cm at load average 6 on 2 cores, SIH's IMU noise along body y)
    assert px4["ekf_vs_truth"]["pos_rmse_m"] < 0.40, px4["ekf_vs_truth"]
    states = [s for _, s in px4["nav_states"]]
    assert NAV_OFFBOARD in states, px4["nav_states"]
    lost = px4["ev_s"]["last"]
    assert m["faults"][0]["service"] == "estimator" and not m["faults"][0]["restarted"]
    assert px4["failsafe_s"], "no failsafe after the vision loss"
    fs_start = px4["failsafe_s"][0][0]
    assert 0.2 < fs_start - lost < 5.0, (lost, px4["failsafe_s"])
    after = [s for t, s in px4["nav_states"] if t >= lost]
    assert after and after[-1] in (NAV_DESCEND, NAV_LAND), px4["nav_states"]
    assert json.loads((out / "metrics.json").read_text())["px4"]["ev_pos"]["fused"] == px4["ev_pos"]["fused"]
    assert not any(p.name().startswith("px4") for p in _children())


def test_offboard_loss_on_px4_lands(tmp_path: Path) -> None:
    """kill -9 of the offboard service mid-hover: the bridge stops streaming, PX4 fails safe to a landing.

    Steps: the hover of configs/scenarios/qr01-px4-hover.yaml on PX4 SITL with one fault instead
    of its own: offboard killed 10 s after it started, not restarted (the flight then ends
    after the landing linger). Read PX4's ULog: offboard_control_mode (one per setpoint the
    bridge sent), failsafe_flags, vehicle_status.
    Result: the bridge stops within its setpoint_timeout_s (0.5 s) of the last Setpoint; PX4
    raises offboard_control_signal_lost COM_OF_LOSS_T (1 s in qr01-sih.params) after the last
    setpoint it got, and leaves OFFBOARD for AUTO_LAND (COM_OBL_RC_ACT 4; DESCEND if its
    position is invalid at that moment) then: measured 1.09 s after the last setpoint, AUTO_LAND.
    """
    from dataclasses import replace

    import numpy as np
    from pyulog import ULog

    from apps.experiment.faults import Fault
    from apps.experiment.live import run_live
    from apps.experiment.scenario import load_scenario

    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-px4-hover.yaml")
    m = run_live(
        replace(scn, faults=(Fault(10.0, "offboard", None),)), tmp_path / "flight", autopilot="px4-sitl"
    )
    assert m["faults"][0]["service"] == "offboard" and not m["faults"][0]["restarted"]
    ulog = ULog(
        str(tmp_path / "flight" / "px4.ulg"), ["offboard_control_mode", "failsafe_flags", "vehicle_status"]
    )
    d = {x.name: x.data for x in ulog.data_list}
    last_sp = d["offboard_control_mode"]["timestamp"][-1] / 1e6
    ff = d["failsafe_flags"]
    t_ff = ff["timestamp"] / 1e6
    lost = t_ff[(t_ff > last_sp) & (ff["offboard_control_signal_lost"] == 1)]
    assert len(lost), "PX4 never flagged the offboard signal as lost"
    assert 0.5 < lost[0] - last_sp < 2.0, (last_sp, lost[0])
    vs = d["vehicle_status"]
    t_vs, nav = vs["timestamp"] / 1e6, vs["nav_state"]
    assert nav[t_vs <= last_sp][-1] == NAV_OFFBOARD
    after = nav[t_vs > last_sp]
    changed = t_vs[t_vs > last_sp][after != NAV_OFFBOARD]
    assert len(changed) and changed[0] - last_sp < 2.5, (last_sp, changed[:1])
    assert after[after != NAV_OFFBOARD][0] in (NAV_LAND, NAV_DESCEND), after
    assert np.all(after[: int(np.argmax(after != NAV_OFFBOARD))] == NAV_OFFBOARD)
    assert not any(p.name().startswith("px4") for p in _children())


def _children() -> list[Any]:
    """Our child processes still alive (PX4 must not outlive the flight)."""
    import psutil

    return [p for p in psutil.Process().children(recursive=True) if p.is_running()]


def _feed_px4(sock: Any, core: Any, seconds: float, pose_at: Any, loss: Any = None) -> None:
    """Run the bridge core against PX4 over UDP for ``seconds``; VisionPose at 20 Hz from ``pose_at(t)``.

    ``loss()``, when given, is asked once per datagram either way: True drops it (a lossy link).
    """
    import time

    from apps.px4truth import vision_from_truth

    drop = loss or (lambda: False)

    t0 = time.monotonic()
    next_vo = t0
    seq = 0
    while (now := time.monotonic()) - t0 < seconds:
        try:
            while True:
                data = sock.recv(65536)
                if not drop():
                    core.receive(data)
        except (TimeoutError, BlockingIOError):
            pass
        out = core.tick()
        if now >= next_vo:
            next_vo += 0.05
            seq += 1
            p, rc = pose_at(now - t0)
            truth = {"stamp_ns": time.time_ns(), "p": p, "q": [1.0, 0.0, 0.0, 0.0], "v": [0.0, 0.0, 0.0]}
            out += core.on_vision_pose({**vision_from_truth(truth, seq, "test"), "reset_counter": rc})
        for pkt in out:
            if not drop():
                sock.sendto(pkt, ("127.0.0.1", 14580))
        time.sleep(0.005)


def _boot_and_feed(
    workdir: Path, sock: Any, core: Any, seconds: float, pose_at: Any, loss: Any = None
) -> tuple[Px4Sitl, dict[str, Any]]:
    """Boot PX4 SITL (qr01-sih.params, TIMESYNC at 100 Hz), feed it with ``core``, shut it down.

    Returns the stopped PX4 (for its ULog) and the bridge's status at the end of the feed.
    """
    from tagvio.px4params import load_params

    sitl = Px4Sitl(load_params(PARAMS), workdir=workdir)
    sitl.start()
    try:
        sitl.shell("mavlink", "stream", "-r", "100", "-s", "TIMESYNC", "-u", "14580")
        _feed_px4(sock, core, seconds, pose_at, loss)
        return sitl, core.status()
    finally:
        sitl.stop()


def test_reset_counter_change_resets_ekf2_ev_fusion(tmp_path: Path) -> None:
    """PX4 behaviour the estimators rely on: a reset_counter change makes EKF2 reset to the vision.

    Steps: boot PX4 SITL with configs/px4/qr01-sih.params (on the ground, not armed); our
    BridgeCore on PX4's onboard UDP link sends ODOMETRY at 20 Hz: 8 s at (1, 2, -0.3); then the
    pose jumps 1 m in x with the same reset_counter (4 s); then 1 m more with reset_counter 1.
    Read PX4's ULog (estimator_aid_src_ev_pos, estimator_status, vehicle_local_position).
    Result: the jump without a counter change is rejected by EKF2's innovation gate and its
    position stays put for at least 0.5 s (measured: 20 samples rejected over 1 s, then EKF2
    resets by itself); after the counter change EKF2 resets its horizontal position
    (reset_count_pos_ne + 1) and is at the new pose within 0.5 s (measured: at once), without
    rejections.
    """
    import socket

    import numpy as np
    from pyulog import ULog

    from services.px4bridge.config import Config
    from services.px4bridge.core import BridgeCore
    from tagvio.clock import WallClock
    from tagvio.px4params import load_params

    def pose_at(t: float) -> tuple[list[float], int]:
        if t < 8.0:
            return [1.0, 2.0, -0.3], 0
        if t < 12.0:
            return [2.0, 2.0, -0.3], 0
        return [3.0, 2.0, -0.3], 1

    sitl = Px4Sitl(load_params(PARAMS), workdir=tmp_path / "px4")
    sitl.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 14540))
        sock.setblocking(False)
        _feed_px4(sock, BridgeCore(Config(), WallClock()), 15.0, pose_at)
    finally:
        sock.close()
        sitl.stop()
    ulog = ULog(
        str(sitl.ulogs()[-1]), ["estimator_aid_src_ev_pos", "estimator_status", "vehicle_local_position"]
    )
    d = {x.name: x.data for x in ulog.data_list}
    ev, st, lp = d["estimator_aid_src_ev_pos"], d["estimator_status"], d["vehicle_local_position"]
    t_ev = ev["timestamp"] / 1e6
    obs = ev["observation[0]"]
    jump1 = t_ev[np.argmax(obs > 1.5)]
    jump2 = t_ev[np.argmax(obs > 2.5)]
    t_lp = lp["timestamp"] / 1e6
    x_at = lambda t: float(np.interp(t, t_lp, lp["x"]))  # noqa: E731
    rejected = ev["innovation_rejected"].astype(bool)
    assert rejected[(t_ev > jump1) & (t_ev < jump1 + 1.0)].any()
    assert x_at(jump1 + 0.5) < 1.5, x_at(jump1 + 0.5)
    resets = st["reset_count_pos_ne"]
    t_st = st["timestamp"] / 1e6
    before = resets[t_st < jump2][-1]
    assert resets[t_st > jump2 + 0.5][0] == before + 1
    assert abs(x_at(jump2 + 0.5) - 3.0) < 0.1, x_at(jump2 + 0.5)
    assert not rejected[(t_ev > jump2 + 0.2) & (t_ev < jump2 + 2.0)].any()


def test_px4bridge_restart_keeps_px4_fusing_correct_stamps(tmp_path: Path) -> None:
    """px4bridge restarted against a PX4 whose timesync converged on the previous instance.

    Steps: boot PX4 SITL (qr01-sih.params; its TIMESYNC stream at 100 Hz, as the px4-sitl
    backend does); bridge A (BridgeCore on PX4's onboard UDP link) sends a stationary
    VisionPose at 20 Hz for 9 s, long enough for PX4's own timesync to converge (500 answers);
    A stops and a fresh bridge B (a restart: new timesync, new state) takes over for 6 s.
    Read PX4's ULog (vehicle_visual_odometry: timestamp vs timestamp_sample).
    Result: PX4 used our capture stamps before and after the restart (age != 0: before
    convergence PX4 stamps by arrival, age exactly 0), every sample's age is within +-100 ms
    (a UNIX-stamped pose would be ~1.7e9 s off; measured -17..+13 ms while PX4's filter
    converges, +-5 ms after: SITL's lockstep clock drifts ~1 % against ours), and the vision
    gap at the restart is < 0.5 s.
    """
    import socket

    import numpy as np
    from pyulog import ULog

    from services.px4bridge.config import Config
    from services.px4bridge.core import BridgeCore
    from tagvio.clock import WallClock
    from tagvio.px4params import load_params

    def still(_t: float) -> tuple[list[float], int]:
        return [1.0, 2.0, -0.3], 0

    sitl = Px4Sitl(load_params(PARAMS), workdir=tmp_path / "px4")
    sitl.start()
    sitl.shell("mavlink", "stream", "-r", "100", "-s", "TIMESYNC", "-u", "14580")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 14540))
        sock.setblocking(False)
        _feed_px4(sock, BridgeCore(Config(), WallClock()), 9.0, still)
        restart_hrt_s = (
            float(
                sitl.shell("listener", "vehicle_visual_odometry", "-n", "1")
                .split("timestamp: ")[1]
                .split()[0]
            )
            / 1e6
        )
        _feed_px4(sock, BridgeCore(Config(), WallClock()), 6.0, still)
    finally:
        sock.close()
        sitl.stop()
    vo = ULog(str(sitl.ulogs()[-1]), ["vehicle_visual_odometry"]).data_list[0].data
    t = vo["timestamp"] / 1e6
    age = (vo["timestamp"].astype(np.int64) - vo["timestamp_sample"].astype(np.int64)) / 1e6
    before, after = t < restart_hrt_s, t > restart_hrt_s + 1.0
    assert (age[before] != 0).any() and (age[after] != 0).sum() > 50, (age[before][-5:], age[after][:5])
    assert (np.abs(age) < 0.1).all(), (age.min(), age.max())
    gaps = np.diff(t[t > restart_hrt_s - 1.0])
    assert gaps.max() < 0.5, gaps.max()


def test_px4_restart_the_bridge_rebinds_resyncs_and_px4_fuses_again(tmp_path: Path) -> None:
    """PX4 itself restarts (a reboot after a parameter change, a brown-out) under a running bridge.

    Steps: boot PX4 SITL (qr01-sih.params, TIMESYNC at 100 Hz); one BridgeCore feeds a
    stationary VisionPose at 20 Hz for 8 s; PX4 is shut down and booted again in a fresh
    working dir (its clock starts again near 0); the SAME core goes on for 20 s.
    Result: the bridge sees the new boot (a timesync jump, or a link loss if the boot outlasts
    the link timeout), restarts its timesync and
    converges on the new clock (the offset moves by the seconds PX4 had been up, not by the
    ~1.7e9 s of a UNIX stamp); the second PX4 fuses the vision (cs_ev_pos) with our capture
    stamps (age within +-100 ms, not PX4's arrival stamping only). Measured: one timesync jump
    (or one link loss when the boot took > 3 s), offset -10.9 s, PX4 stamping with our capture
    times from 6.9 s after its boot (its 500 TIMESYNC answers at 100 Hz), 279 of 391 samples.
    """
    import socket

    import numpy as np
    from pyulog import ULog

    from services.px4bridge.config import Config
    from services.px4bridge.core import BridgeCore
    from tagvio.clock import WallClock

    def still(_t: float) -> tuple[list[float], int]:
        return [1.0, 2.0, -0.3], 0

    core = BridgeCore(Config(), WallClock())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 14540))
    sock.setblocking(False)
    try:
        _, before = _boot_and_feed(tmp_path / "px4-a", sock, core, 8.0, still)
        second, after = _boot_and_feed(tmp_path / "px4-b", sock, core, 20.0, still)
    finally:
        sock.close()
    assert before["timesync_converged"] and after["timesync_converged"], (before, after)
    # PX4 rebooted within the link timeout, so its HEARTBEATs barely paused: the bridge sees the
    # new boot as a clock jump (timesync restarts), or as a link loss when the boot takes longer
    names = (
        "timesync_jump",
        "link_lost",
        "link_up",
        "vo_forwarded",
        "timesync_answered",
        "timesync_unanswered",
    )
    counts = {k: core.stats.counter(k) for k in names}
    print(
        "bridge counters:", counts, "offsets ms:", before["timesync_offset_ms"], after["timesync_offset_ms"]
    )
    assert counts["timesync_jump"] + counts["link_lost"] >= 1, counts
    jump_s = (after["timesync_offset_ms"] - before["timesync_offset_ms"]) / 1e3
    # offset = PX4's clock - ours: the new PX4 booted later, so its clock is behind by about that
    assert -120.0 < jump_s < -1.0, jump_s
    ulog = ULog(str(second.ulogs()[-1]), ["vehicle_visual_odometry", "estimator_status_flags"])
    d = {x.name: x.data for x in ulog.data_list}
    vo, flags = d["vehicle_visual_odometry"], d["estimator_status_flags"]
    age = (vo["timestamp"].astype(np.int64) - vo["timestamp_sample"].astype(np.int64)) / 1e6
    print(
        "ages != 0:",
        int((age != 0).sum()),
        "of",
        len(age),
        "first stamped at",
        vo["timestamp"][np.argmax(age != 0)] / 1e6,
    )
    assert (age != 0).sum() > 20, age[-5:]
    assert (np.abs(age) < 0.1).all(), (age.min(), age.max())
    assert flags["cs_ev_pos"].any()


def test_lossy_link_to_px4_keeps_ev_fusion_and_the_watchdog_recovers(tmp_path: Path) -> None:
    """20 % of the datagrams lost both ways between the bridge and PX4 (a marginal radio or UART).

    Steps: boot PX4 SITL (qr01-sih.params, TIMESYNC at 100 Hz); one BridgeCore feeds a
    stationary VisionPose at 20 Hz for 25 s through a link that drops each datagram with
    probability 0.2 (seeded), both directions; then 4 s on a clean link (the watchdog may have
    just tripped when the loss ends: the link must come back).
    Result: the bridge's timesync converges and stays so; its HEARTBEAT watchdog (3 s) trips
    only when three of PX4's 1 Hz HEARTBEATs in a row are lost (measured, not asserted) and every
    loss recovers without a UNIX-stamped pose; over the last 15 s more than two thirds of the
    poses reach vehicle_visual_odometry and EKF2 fuses vision (cs_ev_pos) all but 0.75 s of
    them, plus up to 1.5 s for each watchdog trip (the bridge holds poses until the link and
    the timesync are back). Measured in three runs: 78-81 % of the poses, EV fusion on 100 %,
    longest gap 0.2-0.35 s; in a CI run with one trip, on 93.9 %; in another with one trip,
    192 of the ~300 poses, EV fusion on 87 %, longest gap 2.33 s (the poses the bridge holds).
    Before the bridge stopped falling back to UNIX stamps for an autopilot it had synchronised
    (core.py), a watchdog trip under this loss sent such poses and EV fusion was on 55 %.
    """
    import random
    import socket

    import numpy as np
    from pyulog import ULog

    from services.px4bridge.config import Config
    from services.px4bridge.core import BridgeCore
    from tagvio.clock import WallClock

    rng = random.Random(20)
    fed_s = [0.0]  # seconds since the feed started (PX4 up), as pose_at last saw them

    def still(t: float) -> tuple[list[float], int]:
        fed_s[0] = t
        return [1.0, 2.0, -0.3], 0

    def loss() -> bool:  # 25 s lossy, then a clean link
        return fed_s[0] < 25.0 and rng.random() < 0.2

    core = BridgeCore(Config(), WallClock())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 14540))
    sock.setblocking(False)
    try:
        sitl, _ = _boot_and_feed(tmp_path / "px4", sock, core, 29.0, still, loss=loss)
    finally:
        sock.close()
    counts = core.stats.snapshot()["counters"]
    print("bridge counters over the lossy link:", counts)
    assert core.status()["timesync_converged"] and core.link_up
    assert counts["link_up"] == counts.get("link_lost", 0) + 1, counts  # every loss recovered
    assert counts.get("vo_sent_unsynced", 0) == 0, counts  # PX4 holds our clock: never a UNIX stamp
    ulog = ULog(str(sitl.ulogs()[-1]), ["vehicle_visual_odometry", "estimator_status_flags"])
    d = {x.name: x.data for x in ulog.data_list}
    vo, flags = d["vehicle_visual_odometry"], d["estimator_status_flags"]
    t_end = vo["timestamp"][-1] / 1e6 - 4.0  # the lossy part's end: the link healed for the last 4 s
    t0 = t_end - 15.0
    window = (vo["timestamp"] / 1e6 > t0) & (vo["timestamp"] / 1e6 <= t_end)
    got = int(window.sum())
    t_fl = flags["timestamp"] / 1e6
    edges = np.clip(np.append(t_fl, t_end), t0, t_end)
    on = float(np.sum(np.diff(edges) * flags["cs_ev_pos"])) / 15.0  # time-weighted: flags come on change
    gap = float(np.diff(vo["timestamp"][window] / 1e6).max())
    print(
        f"last 15 lossy s at PX4: {got} vision samples of ~300 sent, EV fusion on {on:.0%}, longest gap {gap:.2f} s"
    )
    # a watchdog trip is the bridge's rule (no poses to a silent autopilot until the link and
    # timesync are back: about 1 s), so each trip may cost EV fusion up to 1.5 s of the 15
    # and the samples of up to 2.5 s (20 Hz, 20 % lost: 40)
    trips = counts.get("link_lost", 0)
    assert got > 200 - 40 * trips, (got, trips)  # 20 % lost of 20 Hz, a few more while the link was down
    assert (1.0 - on) * 15.0 <= 0.75 + 1.5 * trips, (on, trips)
