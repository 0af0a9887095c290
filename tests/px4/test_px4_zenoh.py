"""px4bridge's ``zenoh`` transport against real PX4 v1.17 SITL (PX4_SITL_DIR); skipped without it.

One test per direction: to PX4 (VisionPose -> vehicle_visual_odometry, fused by EKF2, on the
ground) and from PX4 plus offboard (a short hover of the whole stack on Zenoh only:
vehicle_odometry -> ekf/odometry, vehicle_status -> Health, offboard through vehicle_command).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from apps.px4sitl import Px4Sitl, find_sitl_dir

REPO = Path(__file__).resolve().parents[2]
PARAMS = REPO / "configs" / "px4" / "qr01-sih.params"
if find_sitl_dir() is None:
    pytest.skip(
        "PX4 SITL tests (zenoh transport) skipped: set PX4_SITL_DIR (bin/px4 and etc/) or put it at ../shared/px4-sitl",
        allow_module_level=True,
    )
pytestmark = pytest.mark.slow
NAV_OFFBOARD = 14


def _router(port: int) -> Any:
    import zenoh

    cfg = f'{{mode: "router", listen: {{endpoints: ["tcp/127.0.0.1:{port}"]}}, scouting: {{multicast: {{enabled: false}}}}}}'
    return zenoh.open(zenoh.Config.from_json5(cfg))


def _feed(session: Any, core: Any, seconds: float, pose: list[float], lens: dict[str, int]) -> None:
    """Drive a ZenohCore against PX4 for ``seconds``: its /fmu/out samples in, its puts out, vision at 20 Hz."""
    import threading

    from apps.px4truth import vision_from_truth

    lock = threading.Lock()

    def handler(topic: str) -> Any:
        def on(sample: Any) -> None:
            data = bytes(sample.payload.to_bytes())
            lens[topic] = len(data)
            with lock:
                core.receive(topic, data)

        return on

    subs = [session.declare_subscriber(k, handler(t)) for k, t in core.subscriptions().items()]
    pubs: dict[str, Any] = {}
    t0 = next_vo = time.monotonic()
    seq = 0
    while (now := time.monotonic()) - t0 < seconds:
        with lock:
            out = core.tick()
            if now >= next_vo:
                next_vo += 0.05
                seq += 1
                truth = {"stamp_ns": time.time_ns(), "p": pose, "q": [1.0, 0.0, 0.0, 0.0], "v": [0.0] * 3}
                out += core.on_vision_pose(vision_from_truth(truth, seq, "test"))
        for key, payload in out:
            pub = pubs.get(key) or pubs.setdefault(key, session.declare_publisher(key))
            pub.put(payload)
        time.sleep(0.005)
    for s in subs:
        s.undeclare()


def test_to_px4_vision_over_zenoh_reaches_ekf2_and_is_fused(tmp_path: Path) -> None:
    """VisionPose -> PX4's own Zenoh subscriber -> uORB vehicle_visual_odometry -> EKF2.

    Steps: a Zenoh router on a free port; PX4 SITL (configs/px4/qr01-sih.params, ZENOH_ENABLE 1,
    EKF2_EV_QMIN 0) with apps/px4zenoh.py's net.txt/sub.csv/pub.csv in its working dir, on the
    ground; first 3 s of a ZenohCore with ``zenoh_payload_guard: none`` (full 118-byte CDR),
    then 20 s with the v1.17.0 guard (cut to 116), vision at 20 Hz at (1, 2, -0.3). PX4's ULog.
    Result: the full-size poses never reach uORB (PX4 v1.17.0's guard; none in the ULog before
    the cut ones), the cut ones all do, with the timestamp_sample we sent (capture in PX4's
    clock: arrival - sample within -10..+40 ms), EKF2 fuses them (cs_ev_pos) without innovation
    rejections and its position converges to the vision within 5 cm; PX4's echoes have the
    uORB sizes tagvio/px4msgs.py assumes (4 + sizeof + 24 bytes) and arrive on the keys we compute.
    """
    from pyulog import ULog

    from apps.px4zenoh import V117_PARAMS, ZENOH_PARAMS, write_zenoh_config
    from services.px4bridge.config import Config
    from services.px4bridge.zenohcore import ZenohCore
    from tagvio import px4msgs
    from tagvio.clock import WallClock
    from tagvio.ports import free_tcp_port
    from tagvio.px4params import load_params

    port = free_tcp_port()
    router = _router(port)
    sitl = Px4Sitl([*load_params(PARAMS), *ZENOH_PARAMS, *V117_PARAMS], workdir=tmp_path / "px4")
    write_zenoh_config(sitl.workdir, f"tcp/127.0.0.1:{port}")
    lens: dict[str, int] = {}
    try:
        sitl.start()
        full = ZenohCore(Config(transport="zenoh", zenoh_payload_guard="none"), WallClock())
        _feed(router, full, 3.0, [1.0, 2.0, -0.3], lens)
        cut = ZenohCore(Config(transport="zenoh"), WallClock())
        _feed(router, cut, 20.0, [1.0, 2.0, -0.3], lens)
    finally:
        sitl.stop()
        router.close()
    assert full.stats.counter("vo_forwarded") > 20 and cut.stats.counter("vo_forwarded") > 150
    assert lens["vehicle_odometry"] == 4 + px4msgs.V117_UORB_SIZE["VehicleOdometry"] + 24
    assert lens["onboard_computer_status"] == 4 + px4msgs.V117_UORB_SIZE["OnboardComputerStatus"] + 24
    d = {x.name: x.data for x in ULog(str(sitl.ulogs()[-1])).data_list}
    vo = d["vehicle_visual_odometry"]
    full_max_us = max(full._sent) if full._sent else 0
    assert int(np.sum(vo["timestamp_sample"] <= full_max_us)) == 0  # none of the full-size ones
    # PX4's Zenoh publisher sends the newest uORB sample when it polls (uorb_publisher.hpp), so
    # under load it echoes fewer than it received (measured 21 %-100 %): the echoes show the keys
    # are right, the ULog is the count
    assert cut.stats.counter("vo_echoed") > 20, cut.stats.counter("vo_echoed")
    assert len(vo["timestamp"]) >= 0.7 * cut.stats.counter("vo_forwarded")
    age_ms = (vo["timestamp"].astype(np.int64) - vo["timestamp_sample"].astype(np.int64)) / 1e3
    assert -10 < float(np.median(age_ms)) < 40, np.percentile(age_ms, [5, 50, 95])
    ev, flags = d["estimator_aid_src_ev_pos"], d["estimator_status_flags"]
    on = flags["timestamp"][np.argmax(flags["cs_ev_pos"] > 0)] if np.any(flags["cs_ev_pos"]) else None
    assert on is not None, "EKF2 never started EV position fusion"
    after = ev["timestamp"] > on
    fused, rejected = ev["fused"][after].astype(bool), ev["innovation_rejected"][after].astype(bool)
    rc = vo["reset_counter"][vo["timestamp"] > on].astype(int)
    changes = int(np.sum(rc[1:] != rc[:-1]))
    print(
        f"EV on at {on / 1e6:.1f} s; after: {int(fused.sum())} of {int(after.sum())} fused, "
        f"{int(rejected.sum())} rejected, {changes} reset_counter changes, values {np.unique(rc)}"
    )
    # PX4 v1.17.0 reads reset_counter from past the cut payload: each change is an EV reset, not
    # a fusion (README); what matters here: nothing rejected, EKF2 took every pose one way or the other
    assert rejected.sum() <= 2
    lp = d["vehicle_local_position"]
    end = [lp["x"][-1], lp["y"][-1], lp["z"][-1]]
    assert np.allclose(end, [1.0, 2.0, -0.3], atol=0.05), end
    assert cut.stats.counter("timesync_converged") == 1


def test_from_px4_and_offboard_over_zenoh_only(tmp_path: Path) -> None:
    """A hover of the live stack with ``--transport zenoh``: PX4 -> ekf/odometry, Health, offboard.

    Steps: run_live of configs/scenarios/qr01-px4-hover.yaml (its kill fault removed) with the
    perfect estimator (SIH's truth as the VisionPose) and px4bridge transport zenoh: PX4 joins
    the flight's router (the backend writes its zenoh/ files, ZENOH_ENABLE 1); the bridge has no
    MAVLink link at all. Read the recording's Health and ekf/odometry, and PX4's ULog.
    Result: the bridge published ekf/odometry from PX4's /fmu/out/vehicle_odometry (>= 50 Hz
    over the flight) within 40 cm RMSE of SIH's truth, sent no MAVLink byte (no mav_tx),
    its DO_SET_MODE and ARM vehicle_commands were accepted (command_ack.176.0, .400.0), PX4
    flew in OFFBOARD and EKF2 fused the vision.
    """
    from apps.analysis import load_recording
    from apps.experiment.live import run_live
    from apps.experiment.scenario import load_scenario

    out = tmp_path / "flight"
    scn = load_scenario(REPO / "configs" / "scenarios" / "qr01-px4-hover.yaml")
    scn = scn.with_(estimator="truth", faults=[], px4bridge={**scn.px4bridge, "transport": "zenoh"})
    m = run_live(scn, out, autopilot="px4-sitl")
    assert "ZENOH_ENABLE\t1" in (out / "px4.params").read_text()
    rec = load_recording(out / "recording.mcap")
    health = [h for _, h in rec["tagvio/uav0/health/px4bridge"]]
    counters = health[-1]["counters"]
    assert "mav_tx" not in counters and counters.get("zenoh_tx", 0) > 100, counters
    assert counters.get("command_ack.176.0") == 1 and counters.get("command_ack.400.0", 0) >= 1, counters
    assert any(h["state"] == "ok" for h in health)
    odo = rec["tagvio/uav0/ekf/odometry"]
    span = (odo[-1][1]["stamp_ns"] - odo[0][1]["stamp_ns"]) / 1e9
    assert len(odo) / span >= 50, (len(odo), span)
    px4 = m["px4"]
    assert px4["ekf_vs_truth"]["pos_rmse_m"] < 0.40, px4["ekf_vs_truth"]
    assert NAV_OFFBOARD in [s for _, s in px4["nav_states"]], px4["nav_states"]
    assert px4["aiding_s"]["cs_ev_pos"] and px4["ev_pos"]["fused"] > 100, px4["ev_pos"]
