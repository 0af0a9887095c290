"""PX4's own view of a flight, from its ULog (pyulog): truth, EKF2 aiding, EV innovations, failsafes.

- :func:`ulog_truth`: ``vehicle_local_position_groundtruth`` + ``vehicle_attitude_groundtruth``
  (SIH's exact state, floats at 250 Hz) as ``tagvio.Truth/1`` messages in the map frame, stamped
  on the UNIX clock (hrt + offset), to replace the 1 cm MAVLink relay in the analysis;
- :func:`px4_view`: EKF2's aiding flags over time (``estimator_status_flags``: when each of
  cs_ev_pos / cs_ev_hgt / cs_ev_yaw / cs_rng_hgt / cs_baro_hgt / cs_gnss_pos / cs_inertial_dead_reckoning
  was on), the EV innovations and test ratios (``estimator_aid_src_ev_pos/_hgt/_yaw``: RMS
  innovation, p99 test ratio, samples fused / rejected), EKF2 resets (``estimator_status``
  reset counters), failsafes and navigation states (``vehicle_status``), and the EKF's own
  error against SIH's truth sampled at EKF2 rate;
- :func:`hover_peak_to_peak`: the true position's peak-to-peak in the hover before the first leg.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tagvio import wire
from tagvio.px4truth import SihFrame

AID_FLAGS = (
    "cs_ev_pos",
    "cs_ev_hgt",
    "cs_ev_yaw",
    "cs_ev_vel",
    "cs_rng_hgt",
    "cs_baro_hgt",
    "cs_gnss_pos",
    "cs_inertial_dead_reckoning",
)
NAV_STATE_OFFBOARD = 14
TOPICS = (
    "vehicle_local_position_groundtruth",
    "vehicle_attitude_groundtruth",
    "vehicle_local_position",
    "estimator_status_flags",
    "estimator_status",
    "estimator_aid_src_ev_pos",
    "estimator_aid_src_ev_hgt",
    "estimator_aid_src_ev_yaw",
    "vehicle_status",
    "vehicle_visual_odometry",
)


def _load(path: Path, topics: tuple[str, ...] = TOPICS) -> dict[str, dict[str, np.ndarray]]:
    from pyulog import ULog

    u = ULog(str(path), list(topics))
    out: dict[str, dict[str, np.ndarray]] = {}
    for d in u.data_list:
        if d.multi_id == 0:
            out[d.name] = d.data
    return out


def ulog_truth(
    path: Path, frame: SihFrame, clock: tuple[np.ndarray, np.ndarray]
) -> list[tuple[int, dict[str, Any]]]:
    """SIH's truth from the ULog as (log_time_ns, Truth/1) in the map frame, UNIX-stamped.

    ``clock`` = (hrt_ns, offset_ns) knots: UNIX ns = hrt + interp (apps/experiment/px4sitl.py).
    """
    t = _load(path, TOPICS[:2])
    lp, at = t.get("vehicle_local_position_groundtruth"), t.get("vehicle_attitude_groundtruth")
    if lp is None or at is None:
        return []
    ts = lp["timestamp_sample"].astype(np.int64)
    p_ned = np.column_stack([lp["x"], lp["y"], lp["z"]]).astype(np.float64)
    v_ned = np.column_stack([lp["vx"], lp["vy"], lp["vz"]]).astype(np.float64)
    R = frame.rotation()
    p = p_ned @ R.T + np.asarray(frame.origin)
    v = v_ned @ R.T
    unix = ts * 1000 + np.interp(ts * 1000.0, clock[0], clock[1]).astype(np.int64)
    ta = at["timestamp_sample"].astype(np.int64)
    qa = np.column_stack([at[f"q[{i}]"] for i in range(4)]).astype(np.float64)
    idx = np.clip(np.searchsorted(ta, ts), 0, len(ta) - 1)
    out = []
    for i in range(len(ts)):
        stamp = int(unix[i])
        msg = {
            **wire.header("tagvio.Truth/1", stamp_ns=stamp, seq=i, source="px4-ulog"),
            "p": [float(x) for x in p[i]],
            "q": frame.q_to_map(qa[idx[i]]),
            "v": [float(x) for x in v[i]],
            "w": [0.0, 0.0, 0.0],
            "armed": True,
            "t_sim_ns": int(ts[i]) * 1000,
        }
        out.append((stamp, msg))
    return out


def _spans(t_s: np.ndarray, on: np.ndarray) -> list[list[float]]:
    """[[t_on, t_off], ...] of a boolean series (seconds)."""
    out: list[list[float]] = []
    start = None
    for ti, v in zip(t_s, on, strict=True):
        if v and start is None:
            start = float(ti)
        elif not v and start is not None:
            out.append([round(start, 2), round(float(ti), 2)])
            start = None
    if start is not None:
        out.append([round(start, 2), round(float(t_s[-1]), 2)])
    return out


def _aid_summary(d: dict[str, np.ndarray] | None, n: int) -> dict[str, Any] | None:
    if d is None or not len(d["timestamp"]):
        return None
    if n == 1:
        innov = d["innovation"].astype(float)[:, None]
        ratio = d["test_ratio"].astype(float)[:, None]
    else:
        innov = np.column_stack([d[f"innovation[{i}]"] for i in range(n)]).astype(float)
        ratio = np.column_stack([d[f"test_ratio[{i}]"] for i in range(n)]).astype(float)
    return {
        "samples": len(innov),
        "fused": int(np.sum(d["fused"])),
        "rejected": int(np.sum(d["innovation_rejected"])),
        "innovation_rms": [round(float(np.sqrt(np.mean(innov[:, i] ** 2))), 5) for i in range(n)],
        "test_ratio_p99": [round(float(np.percentile(ratio[:, i], 99)), 4) for i in range(n)],
    }


def _ekf_vs_truth(t: dict[str, dict[str, np.ndarray]], frame: SihFrame | None) -> dict[str, Any] | None:
    """EKF2's vehicle_local_position (map frame) minus SIH's truth (put in the map), PX4's clock, in offboard."""
    lp, gt, st = (
        t.get(k) for k in ("vehicle_local_position", "vehicle_local_position_groundtruth", "vehicle_status")
    )
    if lp is None or gt is None or frame is None:
        return None
    te = lp["timestamp_sample"].astype(np.int64)
    tg = gt["timestamp_sample"].astype(np.int64)
    sel = np.ones(len(te), dtype=bool)
    if st is not None and len(st["timestamp"]):
        k = np.clip(np.searchsorted(st["timestamp"], te, side="right") - 1, 0, len(st["timestamp"]) - 1)
        sel = (st["nav_state"][k] == NAV_STATE_OFFBOARD) & (st["arming_state"][k] == 2)
    if sel.sum() < 10:
        return None
    R = frame.rotation()
    gp = np.column_stack([np.interp(te[sel], tg, gt[a]) for a in ("x", "y", "z")]) @ R.T + np.asarray(
        frame.origin
    )
    gv = np.column_stack([np.interp(te[sel], tg, gt[a]) for a in ("vx", "vy", "vz")]) @ R.T
    e = np.column_stack([lp[a][sel] for a in ("x", "y", "z")]) - gp
    ev = np.column_stack([lp[a][sel] for a in ("vx", "vy", "vz")]) - gv
    return {
        "samples": int(sel.sum()),
        "pos_rmse_m": round(float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), 5),
        "pos_rmse_xyz_m": [round(float(np.sqrt(np.mean(e[:, i] ** 2))), 5) for i in range(3)],
        "vel_err_std_xyz_mps": [round(float(np.std(ev[:, i])), 4) for i in range(3)],
    }


def _ev_arrival(vo: dict[str, np.ndarray]) -> dict[str, Any]:
    """Capture -> PX4 uORB publication: vehicle_visual_odometry timestamp - timestamp_sample (ms).

    Both in PX4's clock: ``timestamp`` is PX4's on arrival (MAVLink receiver or Zenoh subscriber),
    ``timestamp_sample`` our capture stamp mapped into PX4's clock, so a negative value is a
    mapping error (or the 4 ms ticks of SITL's lockstep clock). ``reset_changes``: samples whose
    reset_counter differs from the one before (each makes EKF2 reset its EV fusion).
    """
    age = (vo["timestamp"].astype(np.int64) - vo["timestamp_sample"].astype(np.int64)) / 1e3
    rc = vo["reset_counter"].astype(int)
    return {
        "samples": len(age),
        "p5_ms": round(float(np.percentile(age, 5)), 2),
        "p50_ms": round(float(np.percentile(age, 50)), 2),
        "p95_ms": round(float(np.percentile(age, 95)), 2),
        "negative": int(np.sum(age < 0)),
        "reset_changes": int(np.sum(rc[1:] != rc[:-1])),
    }


def px4_view(path: Path, frame: SihFrame | None) -> dict[str, Any]:
    """PX4's own view of the flight (module docstring); times in s since PX4's boot.

    ``frame`` None (px4-hil: the truth is ours, not in PX4's ULog): no ``ekf_vs_truth``.
    """
    t = _load(path)
    out: dict[str, Any] = {"ulog": path.name}
    fl = t.get("estimator_status_flags")
    if fl is not None and len(fl["timestamp"]):
        ts = fl["timestamp"] / 1e6
        out["aiding_s"] = {f: _spans(ts, fl[f].astype(bool)) for f in AID_FLAGS if f in fl}
        out["rejections"] = {
            k: int(np.sum(np.diff(fl[k].astype(int)) > 0))
            for k in ("reject_hor_pos", "reject_ver_pos", "reject_yaw")
        }
    for name, n in (("ev_pos", 2), ("ev_hgt", 1), ("ev_yaw", 1)):
        s = _aid_summary(t.get(f"estimator_aid_src_{name}"), n)
        if s is not None:
            out[name] = s
    es = t.get("estimator_status")
    if es is not None and len(es["timestamp"]):
        out["resets"] = {
            k: int(es[k][-1] - es[k][0])
            for k in ("reset_count_pos_ne", "reset_count_pod_d", "reset_count_vel_ne", "reset_count_quat")
        }
    vs = t.get("vehicle_status")
    if vs is not None and len(vs["timestamp"]):
        ts = vs["timestamp"] / 1e6
        out["failsafe_s"] = _spans(ts, vs["failsafe"].astype(bool))
        changes = np.nonzero(np.diff(vs["nav_state"].astype(int)))[0] + 1
        out["nav_states"] = [[round(float(ts[0]), 2), int(vs["nav_state"][0])]] + [
            [round(float(ts[i]), 2), int(vs["nav_state"][i])] for i in changes
        ]
    vo = t.get("vehicle_visual_odometry")
    if vo is not None and len(vo["timestamp"]):
        tv = vo["timestamp"] / 1e6
        gaps = np.nonzero(np.diff(tv) > 0.3)[0]
        out["ev_s"] = {
            "first": round(float(tv[0]), 2),
            "last": round(float(tv[-1]), 2),
            "gaps": [[round(float(tv[i]), 2), round(float(tv[i + 1]), 2)] for i in gaps],
        }
        out["ev_arrival"] = _ev_arrival(vo)
    if vs is not None and len(vs["timestamp"]):
        out["disarmed_s"] = _spans(vs["timestamp"] / 1e6, vs["arming_state"] != 2)
    ekf = _ekf_vs_truth(t, frame)
    if ekf is not None:
        out["ekf_vs_truth"] = ekf
    return out


def px4_view_markdown(view: dict[str, Any]) -> str:
    """A short paragraph of PX4's view for report.md."""
    lines = [f"PX4's own view (ULog {view.get('ulog')}; times s since PX4 boot):"]
    if "hover_p2p_cm" in view:
        lines.append(f"hover peak-to-peak (truth, max axis) {view['hover_p2p_cm']} cm;")
    if "ekf_vs_truth" in view:
        e = view["ekf_vs_truth"]
        lines.append(
            f"EKF2 vs SIH truth at EKF rate (offboard): RMSE {e['pos_rmse_m'] * 100:.2f} cm "
            f"(x/y/z {', '.join(f'{v * 100:.2f}' for v in e['pos_rmse_xyz_m'])} cm), "
            f"velocity error std {e['vel_err_std_xyz_mps']} m/s;"
        )
    for name in ("ev_pos", "ev_hgt", "ev_yaw"):
        if name in view:
            s = view[name]
            lines.append(
                f"{name}: {s['fused']}/{s['samples']} fused, {s['rejected']} rejected, innovation RMS "
                f"{s['innovation_rms']}, test ratio p99 {s['test_ratio_p99']};"
            )
    if "aiding_s" in view:
        on = {k: v for k, v in view["aiding_s"].items() if v}
        lines.append(f"aiding on {on}; rejections {view.get('rejections')};")
    lines.append(
        f"resets {view.get('resets')}; failsafe {view.get('failsafe_s')}; nav states {view.get('nav_states')}."
    )
    return " ".join(lines)


def hover_peak_to_peak(data: Any, length_s: float = 8.0) -> float | None:
    """Largest per-axis peak-to-peak (cm) of the true position in the ``length_s`` before the first leg."""
    from apps.analysis import flown_span

    if len(data.truth_t) < 10 or len(data.setpoint_t) < 3:
        return None
    start, _, _ = flown_span(data)
    tt = data.rel(data.truth_t)
    sel = (tt >= max(start - length_s, 4.0)) & (tt < start)
    if sel.sum() < 10:
        return None
    p = data.truth_p[sel]
    return round(float(np.max(p.max(axis=0) - p.min(axis=0))) * 100.0, 2)


def write_ekf2_plot(path: Path, out_png: Path) -> Path | None:
    """plots/px4_ekf2.png: EV innovations, test ratios and EKF2's aiding flags over PX4's time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = _load(path)
    pos, hgt, fl = (
        t.get(k) for k in ("estimator_aid_src_ev_pos", "estimator_aid_src_ev_hgt", "estimator_status_flags")
    )
    if pos is None or fl is None:
        return None
    fig, ax = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    tp = pos["timestamp"] / 1e6
    for i, name in enumerate("xy"):
        ax[0].plot(tp, pos[f"innovation[{i}]"] * 100, lw=0.8, label=f"EV pos {name}")
        ax[1].plot(tp, pos[f"test_ratio[{i}]"], lw=0.8, label=f"EV pos {name}")
    if hgt is not None:
        ax[0].plot(hgt["timestamp"] / 1e6, hgt["innovation"] * 100, lw=0.8, label="EV height")
        ax[1].plot(hgt["timestamp"] / 1e6, hgt["test_ratio"], lw=0.8, label="EV height")
    rej = np.nonzero(pos["innovation_rejected"])[0]
    ax[0].plot(tp[rej], np.zeros(len(rej)), "rx", label="rejected")
    ax[0].set_ylabel("innovation [cm]")
    ax[0].set_ylim(-20, 20)
    ax[1].set_ylabel("test ratio")
    ax[1].set_yscale("log")
    tf = fl["timestamp"] / 1e6
    for k, f in enumerate(f for f in AID_FLAGS if f in fl):
        ax[2].step(tf, fl[f].astype(float) * 0.8 + k, where="post", lw=1.0, label=f)
    ax[2].set_yticks(range(len(AID_FLAGS)), AID_FLAGS, fontsize=7)
    ax[2].set_xlabel("PX4 time [s since boot]")
    for a in ax[:2]:
        a.legend(fontsize=7, loc="upper right")
        a.grid(alpha=0.3)
    ax[0].set_title("PX4 EKF2 (ULog): external-vision innovations, test ratios, aiding flags")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png
