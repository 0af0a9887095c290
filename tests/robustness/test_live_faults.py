"""kill -9 and restart of live services; garbage on every input key. Real processes, private router.

The stack is livestack.py's: sim <-> UDP relay <-> px4bridge, camera -> detector -> estimator,
recorder, with the vehicle standing on the floor (a flight adds ~10 s of start-up per test on
this 2-core machine, and a kill during the climb, before the IMU biases have converged, lets
the sim drift off the map while vision is out).

Measured per kill (printed, tabled in README.md): ODOMETRY sent during the outage (must be 0:
nothing stale), restart (Popen) -> the restarted service's first output, restart -> first new
ODOMETRY, and the difference (how fast the stack picks up once the service is up).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO / "tests"), str(REPO / "tests" / "robustness")]
from conftest import Procs  # noqa: E402
from livestack import Observer, down, fault, up  # noqa: E402
from samples import sample_messages  # noqa: E402

from tagvio import keys  # noqa: E402
from tagvio.bus import Bus  # noqa: E402
from tagvio.ports import wait_tcp_port  # noqa: E402

GARBAGE_KEYS = {
    "camera": [keys.truth()],
    "detector": [keys.image(), keys.camera_info()],
    "estimator-main": [keys.detections(), keys.ekf_odometry(), keys.camera_info()],
    "px4bridge": [keys.vo(), keys.setpoint()],
}


def _garbage() -> list[bytes]:
    vp = sample_messages()["tagvio.VisionPose/1"]
    vp["p"][0] = float("nan")
    wrong_version = sample_messages()["tagvio.Detections/1"]
    wrong_version["schema"] = "tagvio.Detections/7"
    return [
        b"\x00\xffnot msgpack",
        msgpack.packb([1, 2, 3]),
        msgpack.packb(vp),  # NaN pose
        msgpack.packb(wrong_version),
        msgpack.packb(sample_messages()["tagvio.Health/1"]),  # a valid message of the wrong type
    ]


def _check_recording(path: Path) -> tuple[int, int, str]:
    """Read a recording linearly with the mcap library to its torn tail: (messages, chunks, end)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    n = chunks = 0
    end = "footer"
    with open(path, "rb") as f:
        try:
            for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                n += 1
        except (McapError, EOFError, ValueError) as err:
            end = f"torn tail ({type(err).__name__})"
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, emit_chunks=True).records:
                chunks += isinstance(rec, Chunk)
        except (McapError, EOFError, ValueError):
            pass
    return n, chunks, end


@pytest.mark.slow
def test_garbage_on_every_input_then_kill_detector_and_estimator(procs: Procs, tmp_path: Path) -> None:
    """Garbage on each service's input keys, then kill -9 + restart the detector and the estimator.

    Expected: every garbage message shows up in that service's Health ``bad_input`` and the
    service stays up; during an outage px4bridge sends no ODOMETRY (the vision stream stops,
    nothing stale is repeated); ODOMETRY resumes after the restart.
    """
    st, obs = up(procs, tmp_path)
    try:
        time.sleep(1.2)  # a Health of every service
        before = {s: obs.bad_input(s) for s in GARBAGE_KEYS}
        with Bus("robustness-garbage") as bus:
            pubs = {k: bus.publisher(k) for ks in GARBAGE_KEYS.values() for k in ks}
            time.sleep(1.0)  # a new session's first puts can precede its routes: let them settle
            for payload in _garbage():
                for pub in pubs.values():
                    pub.put_bytes(payload)
                time.sleep(0.1)  # the detector reads images latest-only: a burst would overwrite itself
            time.sleep(2.3)  # two Health periods
        after = {s: obs.bad_input(s) for s in GARBAGE_KEYS}
        n = len(_garbage())
        print(f"\nbad_input before {before} after {after} ({n} payloads per key)")
        assert sorted(st.alive()) == sorted(st.names), "a service died of garbage"
        for s, ks in GARBAGE_KEYS.items():
            # a garbage image may still be overwritten by a real frame before the detector reads it
            # (latest-only ring, counted as dropped): then it is never decoded, which is fine
            expected = n * len(ks) - (n if keys.image() in ks else 0) + (1 if keys.image() in ks else 0)
            assert after[s] - before[s] >= expected, (s, before[s], after[s])
        results = [fault(st, obs, n) for n in ("detector", "estimator")]
        print("", *results, sep="\n")
    finally:
        down(st, obs)
    for r in results:
        assert r["odometry_during_outage"] == 0, r


@pytest.mark.slow
def test_kill_camera_and_px4bridge(procs: Procs, tmp_path: Path) -> None:
    """kill -9 + restart the camera, then px4bridge.

    Expected: no ODOMETRY while either is gone (the bridge's own death is trivially silent; the
    restarted bridge drops poses older than max_age_s, so nothing from before is sent);
    ODOMETRY resumes.
    """
    st, obs = up(procs, tmp_path)
    try:
        results = [fault(st, obs, n) for n in ("camera", "px4bridge")]
        print("", *results, sep="\n")
    finally:
        down(st, obs)
    for r in results:
        assert r["odometry_during_outage"] == 0, r


@pytest.mark.slow
def test_kill_router_then_recorder(procs: Procs, zenoh_router: str, tmp_path: Path) -> None:
    """kill -9 the Zenoh router and restart it on the same endpoint; then kill -9 the recorder.

    Expected: no service dies with the router; they reconnect by themselves and ODOMETRY flows
    again (measured: ODOMETRY during the outage — Zenoh peers may keep talking directly — and
    restart -> first ODOMETRY); the recorder's file, killed without a footer, is readable by
    the mcap library up to its last complete chunk.
    """
    import psutil

    st, obs = up(procs, tmp_path)
    try:
        port = int(zenoh_router.rsplit(":", 1)[1])
        router = next(
            p
            for p in psutil.Process(os.getpid()).children()
            if any(
                c.laddr and c.laddr.port == port and c.status == "LISTEN" for c in p.net_connections("tcp")
            )
        )
        argv = router.cmdline()
        t_kill = time.monotonic()
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        time.sleep(1.5)
        during = st.relay.odometry_since(t_kill + 0.3)
        assert sorted(st.alive()) == sorted(st.names), "a service died with the router"
        t_start = time.monotonic()
        new_router = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_tcp_port(port, 10)
            t_up = time.monotonic()
            n_det = len(obs.first["detector"])
            t_first = st.relay.wait_odometry(t_up + 0.5, 20.0)  # + 0.5: not a pose of the old links
            assert t_first is not None, "no ODOMETRY after the router came back"
            print(
                f"\nkill -9 router: ODOMETRY during the 1.5 s outage {len(during)}; restart -> listening "
                f"{t_up - t_start:.2f} s -> ODOMETRY (after +0.5 s) {t_first - t_up:.2f} s; detections "
                f"seen by a router-connected observer since: {len(obs.first['detector']) - n_det}"
            )
            time.sleep(1.0)
            assert sorted(st.alive()) == sorted(st.names)
            st.kill9("recorder")
            n, chunks, end = _check_recording(tmp_path / "rec.mcap")
            print(f"recorder kill -9: {n} messages in {chunks} chunks readable, then {end}")
            assert n > 0 and chunks > 0
        finally:
            new_router.terminate()
            new_router.wait(5)
    finally:
        down(st, obs)


def _counter(obs: Observer, service: str, name: str) -> int:
    return int(obs.health.get(service, {}).get("counters", {}).get(name, 0))


@pytest.mark.slow
def test_live_udp_loss_and_reordering(procs: Procs, tmp_path: Path) -> None:
    """The real UDP link between px4bridge and the sim loses 20 % of datagrams each way and
    delays each by U(0, 60 ms) (poses are 67 ms apart, TIMESYNC 10 ms apart: they overtake
    each other), for 8 s; then the link is clean again.

    Expected: nothing crashes; the sim keeps fusing vision, so its position stays aided (x sigma
    stays small); measured: ODOMETRY sent, delivered, fused, rejected as too old or out of
    order, and whether the bridge declared the link lost (it can: see link_lost below) and
    came back.
    """
    st, obs = up(procs, tmp_path)
    try:
        time.sleep(1.0)  # timesync converged
        r = st.relay
        keys_ = ("ev_fused", "ev_too_old", "ev_out_of_order", "ev_rejected_gate")
        t_a, c_a = obs.fresh_health("sim")
        link_lost_a = _counter(obs, "px4bridge", "link_lost")
        n_sent, n_lost = len(r.to_sim), r.odometry_lost
        t0 = time.monotonic()
        r.loss, r.jitter_s = 0.2, 0.06
        time.sleep(8.0)
        r.loss, r.jitter_s = 0.0, 0.0
        t1 = time.monotonic()
        sent, lost = len(r.to_sim) - n_sent, r.odometry_lost - n_lost
        delivered = len([t for t in list(r.odometry_delivered) if t0 < t <= t1 + 0.1])
        sigma = [math.sqrt(m.pose_covariance[0]) for t, m in list(r.from_sim) if t0 + 0.5 < t <= t1]
        t_b, c_b = obs.fresh_health("sim")
        time.sleep(1.2)
        link_lost = _counter(obs, "px4bridge", "link_lost") - link_lost_a
        ekf = {k: int(c_b.get(f"ekf.{k}", 0)) - int(c_a.get(f"ekf.{k}", 0)) for k in keys_}
        window = len([t for t in list(r.odometry_delivered) if t_a < t <= t_b])
        # the sim folds its counters into Health once a second and publishes it on its own 1 s
        # timer: the counts may lag the arrival by up to 2 s, so a lower bound is what the sim
        # must have fused of the poses delivered up to 2 s before the second Health
        surely_counted = len([t for t in list(r.odometry_delivered) if t_a < t <= t_b - 2.0])
        assert sorted(st.alive()) == sorted(st.names), "a service died on the lossy link"
        after_ok = st.relay.wait_odometry(time.monotonic(), 5.0)
        sim_sigma = [(t, math.sqrt(m.pose_covariance[0])) for t, m in list(r.from_sim) if t > t0 + 0.5]
        fed = sorted(t for t in list(r.odometry_delivered) if t0 < t)
    finally:
        down(st, obs)
    print(
        f"\nlossy link 8 s (20 % loss each way, U(0, 60 ms) delay): ODOMETRY sent {sent}, delivered "
        f"{delivered}, lost {lost}; between two sim Healths {t_b - t_a:.1f} s apart (the 8 s inside): "
        f"{window} delivered, sim EKF {ekf}; bridge link_lost {link_lost}; sim x sigma during the "
        f"loss max {max(sigma):.3f} m, median {sorted(sigma)[len(sigma) // 2]:.3f} m"
    )
    assert sent > 60 and lost > 0 and delivered > 0.6 * sent
    # link_lost is measured, not asserted: the bridge's watchdog wants a HEARTBEAT (1 Hz) within
    # link_timeout_s (3 s), so two lost in a row and a late third declare the link lost (seen in
    # 2 of about 10 runs); the bridge re-binds on the next HEARTBEAT, which the checks below cover
    assert link_lost <= 2
    assert ekf["ev_fused"] > 0.8 * surely_counted, (ekf, surely_counted)
    assert after_ok is not None
    if link_lost == 0:
        assert max(sigma) < 0.1
    else:
        # a watchdog trip holds poses until the next HEARTBEAT gets through (1 Hz, 20 % lost), so
        # how far the sim's EKF drifts depends on how many more were lost (0.32 m seen once): what
        # must hold is that it stayed aided (not the metres of an unaided EKF) and that the first
        # poses after the longest hold brought it back at once
        gap_end = max(itertools.pairwise(fed), key=lambda ab: ab[1] - ab[0])[1]
        back = [sg for t, sg in sim_sigma if gap_end + 1.0 < t]
        assert max(sigma) < 1.0
        assert back and max(back) < 0.1, (gap_end - t0, max(sigma))


@pytest.mark.slow
def test_kill_viz(procs: Procs, tmp_path: Path) -> None:
    """kill -9 the Rerun viz service (saving .rrd segments of 2 s) in the running stack.

    Expected: nothing else notices (ODOMETRY keeps flowing, no other process dies); the
    segments it had finished are complete Rerun recordings (``rerun rrd verify``); the one
    it was writing is torn, and ``rerun rrd print`` still reads what it holds.
    """
    import shutil

    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
    st, obs = up(procs, tmp_path, extra=("viz",))
    try:
        # two finished segments and the open one: viz logs "continuing in" once it has closed
        # the previous file (a file that exists may still be waiting for its predecessor's
        # footer); generous, a loaded core slows the stack's start
        log = tmp_path / "logs" / "viz.log"
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and _text(log).count("viz: continuing in ") < 2:
            time.sleep(0.2)
        assert _text(log).count("viz: continuing in ") >= 2, "viz closed fewer than 2 segments in 120 s"
        time.sleep(1.0)  # mid-segment: the previous one is closed (its footer written) by now
        t_kill = st.kill9("viz")
        time.sleep(1.0)
        st.names.remove("viz")
        assert sorted(st.alive()) == sorted(st.names), "a service died with viz"
        after = len(st.relay.odometry_since(t_kill))
    finally:
        down(st, obs)
    # viz.rrd, viz-001.rrd, viz-002.rrd, ...: the one open at the kill last
    segments = sorted(tmp_path.glob("viz*.rrd"), key=lambda p: int(p.stem.partition("-")[2] or 0))
    assert len(segments) >= 3, segments
    verified = [
        subprocess.run([rerun, "rrd", "verify", str(p)], capture_output=True, text=True).returncode == 0
        for p in segments
    ]
    torn = subprocess.run([rerun, "rrd", "print", str(segments[-1])], capture_output=True, text=True)
    chunks = torn.stdout.count("data columns")
    print(
        f"\nkill -9 viz: ODOMETRY in the 1 s after the kill {after}; segments {[p.name for p in segments]}, "
        f"verified {verified}; the torn one: rrd print exit {torn.returncode}, {chunks} chunks listed"
    )
    assert after > 5
    assert all(verified[:-1])
    assert torn.returncode == 0 and chunks > 0


def _text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


@pytest.mark.slow
def test_kills_mid_flight(tmp_path: Path) -> None:
    """A live flight (configs/scenarios/qr01-hover-faults.yaml): while the vehicle hovers at
    1.1 m, kill -9 the detector, then px4bridge, each restarted 0.5 s later.

    Expected: the flight completes (take-off, step, hover, landing; the offboard service exits
    0); each restarted service produces output again; no failsafe of the autopilot; its
    position error against truth stays small through both faults (the EKF dead-reckons for
    about a second), and vision was really gone for the detector kill.
    """
    from apps import experiment

    out = tmp_path / "flight"
    scenario = str(REPO / "configs" / "scenarios" / "qr01-hover-faults.yaml")
    assert experiment.main([scenario, "--out", str(out), "--live"]) == 0
    faults = json.loads((out / "faults.json").read_text())
    codes = json.loads((out / "timing.json").read_text())["exit_codes"]
    print("", *faults, f"exit codes {codes}", sep="\n")
    assert [f["service"] for f in faults] == ["detector", "px4bridge"]
    assert codes["offboard"] == 0
    com_of_loss_t = yaml.safe_load(Path(scenario).read_text())["sim"]["com_of_loss_t"]
    for f in faults:
        assert f["restarted"] and f["first_output_s"] is not None, f
        outage_s = (f["restart_ns"] - f["kill_ns"]) / 1e9 + f["first_output_s"]
        # a restarted bridge sends vision only once it has the link and the clock again: the
        # EKF dead-reckons until then (vision_back_s, up to a Health period late)
        blind_s = (f["restart_ns"] - f["kill_ns"]) / 1e9 + max(f["first_output_s"], f["vision_back_s"] or 0.0)
        # px4bridge carries the setpoints too: the autopilot's offboard-loss failsafe is right
        # when its restart (slow on a busy machine) kept them away longer than COM_OF_LOSS_T
        allowed = ["offboard_loss"] if f["service"] == "px4bridge" and outage_s > com_of_loss_t else []
        assert f["failsafes"] in ([], allowed), (outage_s, f)
        # the EKF dead-reckons while vision is gone: from the error it had before the fault
        # (same span length), it may grow as a t^2 / 2 for an accelerometer bias a (0.08 m/s^2
        # allowed); the blind time is measured (kill -> restart -> vision back), so a busy
        # machine that restarts a service slowly, or flies worse already, gets the bound it earns
        bound = max(0.03, f["ekf_err_max_before_m"]) + 0.04 * blind_s**2
        assert f["ekf_err_max_m"] < bound, (blind_s, bound, f)
    assert faults[0]["vo_gap_s"] > 0.5  # the detector was down: no pose for the outage
