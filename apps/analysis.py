"""Analysis of a flight: the thesis' metric, errors against simulator truth, availability, latency.

Pure (numpy, matplotlib with the Agg backend, the mcap reader): a flight is a ``FlightData``
built from recorded messages (``FlightData.from_messages`` or ``load_recording``), and
``analyse`` turns it into the metrics dict of DESIGN.md section 5 (exactly its keys):

- ``thesis``: the thesis' own metric (section 4.8): e = EKF position - setpoint, per axis in
  the stationary windows of that axis (X1, X2, Y1, Y2, Z of the square; X, Y, Z1..Z5 of the
  step), mean and standard deviation per window in cm, and ``sigma_e_cm`` = the standard
  deviation of the pooled error e = (e_x | e_y | e_z) (all window samples of all axes
  concatenated, eq. 22). Standard deviations use ddof = 1 as MATLAB's ``std`` (the thesis
  computed them in MATLAB; it calls them "varianza" but quotes cm). Each EKF sample in a
  window is compared with the latest setpoint at its time (zero-order hold).
- ``vo`` / ``ekf``: errors against simulator truth (interpolated at each estimate's stamp):
  RMSE and max of the position error norm, RMSE of the rotation error angle (vo only).
- ``availability``: valid VisionPoses / camera frames (Detections messages) in the flown span.
- ``latency_ms``: VisionPose arrival (recording log time) - capture stamp; ``detector_ms`` /
  ``estimator_ms``: medians of the per-frame compute times the services report.

Windows (see ``windows_from_setpoints``): for each axis, the stretches where its reference
is constant between two motions of that axis, each starting 1 s after the previous motion
ended, within [MotionStart, end of the last motion before landing]; stretches under 2 s are
dropped. The thesis picked its windows by hand (12 s windows of the square's 14 s constant
stretches; the step's rests minus their first second); this rule gives exactly the thesis'
step windows and 11-13 s windows on the square. Times are seconds since the first setpoint
(the offboard trajectory's time 0; the thesis' plots start 1 s before MotionStart).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagvio import keys
from tagvio.geometry import quat_angle_batch

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Window = tuple[str, float, float]

FLOWN_PHASES = ("motion", "rest")


def _arr(rows: Sequence[Sequence[float]], n: int) -> F64:
    return np.asarray(rows, dtype=np.float64).reshape(-1, n)


@dataclass
class FlightData:
    """The time series of one flight (stamps in ns, map frame, z down)."""

    setpoint_t: I64
    setpoint_p: F64
    setpoint_phase: list[str]
    ekf_t: I64
    ekf_p: F64
    truth_t: I64
    truth_p: F64
    truth_q: F64
    vo_t: I64
    vo_valid: NDArray[np.bool_]
    vo_p: F64
    vo_q: F64
    vo_arrival_t: I64
    vo_compute_ms: F64
    det_t: I64
    det_ms: F64
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def t0_ns(self) -> int:
        """Time origin: the first setpoint (trajectory time 0)."""
        if len(self.setpoint_t):
            return int(self.setpoint_t[0])
        return int(min((int(a[0]) for a in (self.ekf_t, self.truth_t, self.det_t) if len(a)), default=0))

    def rel(self, t_ns: I64) -> F64:
        """Seconds since t0_ns."""
        return (np.asarray(t_ns, dtype=np.int64) - self.t0_ns).astype(np.float64) / 1e9

    @classmethod
    def from_messages(
        cls,
        per_key: Mapping[str, Sequence[tuple[int, Mapping[str, Any]]]],
        *,
        vehicle: str = keys.DEFAULT_VEHICLE,
        vo_name: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> FlightData:
        """From ``{key: [(log_time_ns, message), ...]}`` (a recording, or the lockstep runner's log).

        ``vo_name`` picks ``tagvio/<v>/vo/<name>``; None takes the first vo key present.
        """

        def get(key: str) -> Sequence[tuple[int, Mapping[str, Any]]]:
            return per_key.get(key, ())

        if vo_name is None:
            prefix = keys.vo(vehicle, "x")[:-1]
            names = sorted(k[len(prefix) :] for k in per_key if k.startswith(prefix))
            vo_name = names[0] if names else "main"
        sp = get(keys.setpoint(vehicle))
        ekf = get(keys.ekf_odometry(vehicle))
        tr = get(keys.truth(vehicle))
        vo = get(keys.vo(vehicle, vo_name))
        det = get(keys.detections(vehicle))
        return cls(
            setpoint_t=np.array([m["stamp_ns"] for _, m in sp], dtype=np.int64),
            setpoint_p=_arr([m["p"] for _, m in sp], 3),
            setpoint_phase=[str(m.get("phase") or "") for _, m in sp],
            ekf_t=np.array([m["stamp_ns"] for _, m in ekf], dtype=np.int64),
            ekf_p=_arr([m["p"] for _, m in ekf], 3),
            truth_t=np.array([m["stamp_ns"] for _, m in tr], dtype=np.int64),
            truth_p=_arr([m["p"] for _, m in tr], 3),
            truth_q=_arr([m["q"] for _, m in tr], 4),
            vo_t=np.array([m["stamp_ns"] for _, m in vo], dtype=np.int64),
            vo_valid=np.array([bool(m["valid"]) for _, m in vo], dtype=bool),
            vo_p=_arr([m["p"] for _, m in vo], 3),
            vo_q=_arr([m["q"] for _, m in vo], 4),
            vo_arrival_t=np.array([t for t, _ in vo], dtype=np.int64),
            vo_compute_ms=np.array([float(m.get("compute_ms", 0.0)) for _, m in vo]),
            det_t=np.array([m["stamp_ns"] for _, m in det], dtype=np.int64),
            det_ms=np.array([float(m.get("detector_ms", 0.0)) for _, m in det]),
            meta={"vo_name": vo_name, **(meta or {})},
        )


# --- windows -------------------------------------------------------------------------------


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, end) index runs where mask is true."""
    out = []
    i, n = 0, len(mask)
    while i < n:
        if mask[i]:
            j = i
            while j < n and mask[j]:
                j += 1
            out.append((i, j))
            i = j
        else:
            i += 1
    return out


def flown_span(data: FlightData) -> tuple[float, float, float]:
    """``(motion_start, analysis_end, land_start)`` in seconds since t0, from the setpoint phases.

    analysis_end: the start of the final rest if the trajectory returned to its starting
    point before landing (square, step), else the start of the landing (hover).
    """
    t = data.rel(data.setpoint_t)
    ph = np.array(data.setpoint_phase)
    if not len(t):
        return 0.0, 0.0, 0.0
    flown = np.isin(ph, FLOWN_PHASES)
    if not flown.any():
        return float(t[0]), float(t[-1]), float(t[-1])
    i0 = int(np.argmax(flown))
    land = np.nonzero((ph == "land") | (ph == "done"))[0]
    land = land[land > i0]
    i_land = int(land[0]) if len(land) else len(t) - 1
    motion_start, land_start = float(t[i0]), float(t[i_land])
    rests = _runs(ph[:i_land] == "rest")
    end = land_start
    if rests:
        a, _ = rests[-1]
        if np.allclose(data.setpoint_p[a], data.setpoint_p[i0], atol=1e-6):
            end = float(t[a])
    return motion_start, end, land_start


def windows_from_setpoints(data: FlightData, *, settle_s: float = 1.0, min_s: float = 2.0) -> list[Window]:
    """The stationary windows of each axis from the recorded setpoints (module docstring)."""
    t = data.rel(data.setpoint_t)
    if len(t) < 3:
        return []
    start, end, _ = flown_span(data)
    inside = (t >= start - 1e-9) & (t <= end + 1e-9)
    out: list[Window] = []
    for k, axis in enumerate("XYZ"):
        p = data.setpoint_p[:, k]
        moving = np.zeros(len(t), dtype=bool)
        step = np.abs(np.diff(p)) > 1e-9
        moving[:-1] |= step
        moving[1:] |= step
        moving &= inside
        w0 = start
        stretches: list[tuple[float, float]] = []
        for r0, r1 in _runs(moving):
            stretches.append((w0, float(t[r0])))
            w0 = float(t[r1 - 1]) + settle_s
        stretches.append((w0, end))
        kept = [(a, min(b, end)) for a, b in stretches if min(b, end) - a >= min_s]
        for i, (a, b) in enumerate(kept):
            out.append((axis if len(kept) == 1 else f"{axis}{i + 1}", round(a, 3), round(b, 3)))
    return out


# --- metrics -------------------------------------------------------------------------------


def _interp_p(t_q: I64, t: I64, p: F64) -> F64:
    tq = t_q.astype(np.float64)
    tt = t.astype(np.float64)
    return np.stack([np.interp(tq, tt, p[:, k]) for k in range(3)], axis=1)


def _interp_q(t_q: I64, t: I64, q: F64) -> F64:
    """Normalised linear interpolation of quaternions (sign-aligned), fine at truth rates."""
    q = q.copy()
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    out = np.stack([np.interp(t_q.astype(np.float64), t.astype(np.float64), q[:, k]) for k in range(4)], 1)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _rmse(e: F64) -> float | None:
    return float(np.sqrt(np.mean(e**2))) if len(e) else None


def _max(e: F64) -> float | None:
    return float(np.max(e)) if len(e) else None


def _pct(x: F64, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


def _r(x: float | None, nd: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def thesis_metric(data: FlightData, windows: Sequence[Window]) -> dict[str, Any]:
    """``{"windows": [{axis, t0, t1, mean_cm, std_cm}], "sigma_e_cm"}`` (module docstring)."""
    te = data.rel(data.ekf_t)
    ts = data.rel(data.setpoint_t)
    out = []
    pooled: list[F64] = []
    for name, a, b in windows:
        k = "XYZ".index(name[0])
        sel = (te >= a) & (te <= b)
        if len(ts) == 0 or not sel.any():
            out.append({"axis": name, "t0": a, "t1": b, "mean_cm": None, "std_cm": None, "n": 0})
            continue
        idx = np.clip(np.searchsorted(ts, te[sel], side="right") - 1, 0, len(ts) - 1)
        e = (data.ekf_p[sel, k] - data.setpoint_p[idx, k]) * 100.0
        pooled.append(e)
        std = float(np.std(e, ddof=1)) if len(e) > 1 else 0.0
        out.append(
            {"axis": name, "t0": a, "t1": b, "mean_cm": _r(float(np.mean(e)), 3), "std_cm": _r(std, 3)}
        )
        out[-1]["n"] = len(e)
    allv = np.concatenate(pooled) if pooled else np.zeros(0)
    sigma = float(np.std(allv, ddof=1)) if len(allv) > 1 else None
    return {"windows": out, "sigma_e_cm": _r(sigma, 3)}


def analyse(
    data: FlightData,
    *,
    windows: Sequence[Window] | None = None,
    info: Mapping[str, Any] | None = None,
    timing: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The metrics dict of DESIGN.md section 5 (exactly its keys; numbers rounded for stable diffs).

    Args:
        data: the flight.
        windows: thesis windows (default: from the setpoints).
        info: scenario, estimator, vehicle, trajectory, seed.
        timing: overrides for ``latency_ms`` / ``detector_ms`` / ``estimator_ms`` (lockstep
            runs report their modelled, deterministic delays here).
    """
    info = dict(info or {})
    wins = list(windows) if windows is not None else windows_from_setpoints(data)
    start, _end, land = flown_span(data)
    span_ns = (data.t0_ns + int(start * 1e9), data.t0_ns + int(land * 1e9))

    def in_span(t: I64) -> NDArray[np.bool_]:
        return (t >= span_ns[0]) & (t <= span_ns[1])

    frames = int(in_span(data.det_t).sum())
    vsel = in_span(data.vo_t) & data.vo_valid
    poses = int(vsel.sum())
    vo_err = np.zeros(0)
    rot_err = np.zeros(0)
    ekf_err = np.zeros(0)
    if len(data.truth_t) > 1:
        if poses:
            tp = _interp_p(data.vo_t[vsel], data.truth_t, data.truth_p)
            vo_err = np.linalg.norm(data.vo_p[vsel] - tp, axis=1)
            tq = _interp_q(data.vo_t[vsel], data.truth_t, data.truth_q)
            rot_err = np.degrees(quat_angle_batch(data.vo_q[vsel], tq))
        esel = in_span(data.ekf_t)
        if esel.any():
            ekf_err = np.linalg.norm(
                data.ekf_p[esel] - _interp_p(data.ekf_t[esel], data.truth_t, data.truth_p), axis=1
            )
    lat = (data.vo_arrival_t[vsel] - data.vo_t[vsel]).astype(np.float64) / 1e6
    timing = dict(timing or {})
    thesis = thesis_metric(data, wins)
    for w in thesis["windows"]:
        w.pop("n", None)
    return {
        "scenario": info.get("scenario"),
        "estimator": info.get("estimator"),
        "vehicle": info.get("vehicle"),
        "trajectory": info.get("trajectory"),
        "seed": info.get("seed"),
        "frames": frames,
        "poses": poses,
        "availability": _r(poses / frames if frames else 0.0),
        "vo": {"rmse_m": _r(_rmse(vo_err)), "max_m": _r(_max(vo_err)), "rot_rmse_deg": _r(_rmse(rot_err), 3)},
        "ekf": {"rmse_m": _r(_rmse(ekf_err)), "max_m": _r(_max(ekf_err))},
        "thesis": thesis,
        "latency_ms": timing.get("latency_ms") or {"p50": _r(_pct(lat, 50), 3), "p99": _r(_pct(lat, 99), 3)},
        "detector_ms": timing.get("detector_ms")
        or {"p50": _r(_pct(data.det_ms[in_span(data.det_t)], 50), 3)},
        "estimator_ms": timing.get("estimator_ms") or {"p50": _r(_pct(data.vo_compute_ms[vsel], 50), 3)},
    }


def motion_split(data: FlightData, *, rest_mps: float = 0.05, moving_mps: float = 0.2) -> dict[str, Any]:
    """VO position RMSE against truth at rest and in motion (extra.json, matrix tables; not metrics.json).

    At rest: truth speed below ``rest_mps``; moving: above ``moving_mps``; both within the
    flown span. Separates the estimator's noise (rest) from its lag (a FIR averages the last
    frames: in motion it trails the truth by about half its length).
    """
    start, _end, land = flown_span(data)
    v = (
        data.vo_valid
        & (data.vo_t >= data.t0_ns + int(start * 1e9))
        & (data.vo_t <= data.t0_ns + int(land * 1e9))
    )
    if len(data.truth_t) < 2 or not v.any():
        return {"rest_rmse_m": None, "moving_rmse_m": None, "rest_n": 0, "moving_n": 0}
    tt = data.truth_t.astype(np.float64)
    dt = np.diff(tt) / 1e9
    speed = np.r_[0.0, np.linalg.norm(np.diff(data.truth_p, axis=0), axis=1) / np.where(dt > 0, dt, np.inf)]
    sp = np.interp(data.vo_t[v].astype(np.float64), tt, speed)
    e = np.linalg.norm(data.vo_p[v] - _interp_p(data.vo_t[v], data.truth_t, data.truth_p), axis=1)
    rest, mov = e[sp < rest_mps], e[sp > moving_mps]
    return {
        "rest_rmse_m": _r(_rmse(rest)),
        "moving_rmse_m": _r(_rmse(mov)),
        "rest_n": len(rest),
        "moving_n": len(mov),
    }


# --- report --------------------------------------------------------------------------------

_AXIS_SYMBOL = {"X": "e_x", "Y": "e_y", "Z": "e_z"}


def _cell(w: Mapping[str, Any]) -> str:
    if w.get("mean_cm") is None:
        return "-"
    return f"{w['mean_cm']:.2f} ± {w['std_cm']:.2f}"


def thesis_table(rows: Sequence[Mapping[str, Any]], label: str = "Algorithm") -> str:
    """Markdown table like the thesis' tables 5-8: one row per metrics dict, cells mean ± std cm."""
    if not rows:
        return ""
    names = [w["axis"] for w in rows[0]["thesis"]["windows"]]
    head = f"| {label} | " + " | ".join(f"{_AXIS_SYMBOL[n[0]]}^{n}" for n in names) + " | σ_e |"
    lines = [head, "|" + "---|" * (len(names) + 2)]
    for m in rows:
        cells = {w["axis"]: _cell(w) for w in m["thesis"]["windows"]}
        sig = m["thesis"]["sigma_e_cm"]
        lines.append(
            f"| {m.get('estimator')} | "
            + " | ".join(cells.get(n, "-") for n in names)
            + f" | {'-' if sig is None else f'{sig:.2f}'} |"
        )
    return "\n".join(lines)


def _f(x: Any, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def truth_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table of the errors against truth, availability and timings.

    A row with an ``extra`` mapping (``vo_motion_split``) gets the VO RMSE at rest and moving.
    """
    split = any("extra" in m for m in rows)
    lines = [
        "| estimator | VO RMSE cm | VO max cm | VO rot RMSE deg | EKF RMSE cm | EKF max cm "
        "| availability | latency p50/p99 ms | detector p50 ms | estimator p50 ms |"
        + (" VO RMSE at rest cm | VO RMSE moving cm |" if split else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|---|" if split else ""),
    ]
    for m in rows:
        vo, ekf, lat = m["vo"], m["ekf"], m["latency_ms"]

        def cm(x: Any, nd: int = 1) -> str:
            return "-" if x is None else f"{100 * x:.{nd}f}"

        lines.append(
            f"| {m.get('estimator')} | {cm(vo['rmse_m'])} | {cm(vo['max_m'])} | {_f(vo['rot_rmse_deg'], '.2f')} "
            f"| {cm(ekf['rmse_m'])} | {cm(ekf['max_m'])} | {_f(m['availability'], '.3f')} "
            f"| {_f(lat['p50'], '.1f')}/{_f(lat['p99'], '.1f')} | {_f(m['detector_ms']['p50'], '.2f')} "
            f"| {_f(m['estimator_ms']['p50'], '.2f')} |"
        )
        if split:
            ms = (m.get("extra") or {}).get("vo_motion_split") or {}
            lines[-1] += f" {cm(ms.get('rest_rmse_m'), 2)} | {cm(ms.get('moving_rmse_m'), 2)} |"
    return "\n".join(lines)


def report_markdown(metrics: Mapping[str, Any], *, notes: Iterable[str] = ()) -> str:
    """report.md of one flight."""
    m = metrics
    wins = ", ".join(f"{w['axis']} [{w['t0']:.1f}, {w['t1']:.1f}] s" for w in m["thesis"]["windows"])
    parts = [
        f"# {m.get('scenario')}: {m.get('estimator')} on {m.get('vehicle')}, {m.get('trajectory')} (seed {m.get('seed')})",
        "",
        "## The thesis' metric (section 4.8)",
        "",
        "EKF position minus setpoint in the stationary windows, mean ± standard deviation in cm "
        "(two decimals: the simulated errors are below the thesis' 1 mm resolution); "
        "σ_e = standard deviation of the pooled error (tables 5-8).",
        "",
        thesis_table([m]),
        "",
        f"Windows (s since the trajectory start): {wins}.",
        "",
        "## Against simulator truth",
        "",
        truth_table([m]),
        "",
        f"Frames {m['frames']}, valid poses {m['poses']} (from MotionStart to the landing).",
        "",
        "## Plots",
        "",
        "![position](plots/position.png)",
        "",
        "![path](plots/path3d.png)",
        "",
        "![error](plots/error.png)",
    ]
    parts += ["", *[f"- {n}" for n in notes]] if notes else []
    return "\n".join(parts) + "\n"


@dataclass(frozen=True)
class _Series:
    """What every plot of a flight shares: relative times, the VO and EKF selections, the title."""

    ts: NDArray[np.float64]  # setpoint, truth, EKF and VO times, s since the trajectory start
    tt: NDArray[np.float64]
    te: NDArray[np.float64]
    tv: NDArray[np.float64]
    v: NDArray[np.bool_]  # valid VO poses
    ek: NDArray[np.bool_]  # EKF samples from the first pose on
    title: str


def _save(fig: Any, path: Path, plt: Any) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_position(plt: Any, data: FlightData, metrics: Mapping[str, Any], s: _Series, path: Path) -> Path:
    """x, y, z against time: reference, EKF, truth, VO poses; the thesis windows in cyan."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    v, ek = s.v, s.ek
    for k, ax in enumerate(axes):
        for w in metrics["thesis"]["windows"]:
            if w["axis"][0] == "XYZ"[k]:
                ax.axvspan(w["t0"], w["t1"], color="cyan", alpha=0.25, lw=0)
        if len(s.tv):
            ax.plot(s.tv[v], data.vo_p[v, k], ".", ms=1.5, color="0.6", label="VO (vision pose)")
        if len(s.tt):
            ax.plot(s.tt, data.truth_p[:, k], "-", lw=0.8, color="tab:green", label="truth")
        if ek.any():
            ax.plot(s.te[ek], data.ekf_p[ek, k], "-", lw=1.0, color="tab:blue", label="EKF estimate")
        if len(s.ts):
            ax.plot(s.ts, data.setpoint_p[:, k], "--", lw=1.0, color="tab:red", label="reference")
        ax.set_ylabel(f"{'xyz'[k]} [m]" + (" (down)" if k == 2 else ""))
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", fontsize=8, ncol=4, markerscale=6)
    axes[0].set_title(f"Position, {s.title}")
    axes[-1].set_xlabel("t [s] since the trajectory start")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _save(fig, path, plt)


def _plot_path3d(plt: Any, data: FlightData, s: _Series, path: Path) -> Path:
    """The 3-D path (altitude up): reference, EKF estimate, truth."""
    fig = plt.figure(figsize=(7, 6))
    ax3 = fig.add_subplot(projection="3d")
    lines: list[tuple[bool, F64, dict[str, Any]]] = [
        (len(s.ts) > 0, data.setpoint_p, {"linestyle": "--", "color": "tab:red", "label": "reference"}),
        (bool(s.ek.any()), data.ekf_p[s.ek], {"color": "tab:blue", "lw": 1, "label": "EKF estimate"}),
        (len(s.tt) > 0, data.truth_p, {"color": "tab:green", "lw": 0.8, "label": "truth"}),
    ]
    for present, p, style in lines:
        if present:
            ax3.plot(p[:, 0], p[:, 1], -p[:, 2], **style)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("altitude -z [m]")
    ax3.set_title(f"3-D path, {s.title}")
    if ax3.get_legend_handles_labels()[0]:
        ax3.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path, plt)


def _plot_errors(plt: Any, data: FlightData, s: _Series, path: Path) -> Path:
    """VO and EKF position errors against truth, per axis, cm."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    v, ek = s.v, s.ek
    if len(data.truth_t) > 1:
        if v.any():
            ev = data.vo_p[v] - _interp_p(data.vo_t[v], data.truth_t, data.truth_p)
            for k in range(3):
                axes[0].plot(s.tv[v], 100 * ev[:, k], ".", ms=1.5, label=f"VO e_{'xyz'[k]}")
        if ek.any():
            ee = data.ekf_p[ek] - _interp_p(data.ekf_t[ek], data.truth_t, data.truth_p)
            for k in range(3):
                axes[1].plot(s.te[ek], 100 * ee[:, k], "-", lw=0.8, label=f"EKF e_{'xyz'[k]}")
    axes[0].set_ylabel("VO - truth [cm]")
    axes[1].set_ylabel("EKF - truth [cm]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, ncol=3, loc="upper right")
    axes[0].set_title(f"Errors against truth, {s.title}")
    axes[-1].set_xlabel("t [s] since the trajectory start")
    fig.tight_layout()
    return _save(fig, path, plt)


def write_plots(data: FlightData, metrics: Mapping[str, Any], out_dir: Path) -> list[Path]:
    """Write the flight's plots into ``out_dir``.

    position.png: x, y, z against time with the reference, the EKF estimate, truth and the
    VO poses, the thesis windows in cyan (like the thesis' figures 35-52); path3d.png: the
    3-D path; error.png: VO and EKF errors against truth.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    v = data.vo_valid
    # the EKF before its first vision fusion sits at its origin: plot it from the first pose on
    ekf_from = int(data.vo_t[v][0]) if v.any() else 0
    ts, te, tt, tv = (data.rel(x) for x in (data.setpoint_t, data.ekf_t, data.truth_t, data.vo_t))
    title = f"{metrics.get('estimator')}, {metrics.get('trajectory')}, {metrics.get('vehicle')}"
    s = _Series(ts=ts, tt=tt, te=te, tv=tv, v=v, ek=data.ekf_t >= ekf_from, title=title)
    return [
        _plot_position(plt, data, metrics, s, out_dir / "position.png"),
        _plot_path3d(plt, data, s, out_dir / "path3d.png"),
        _plot_errors(plt, data, s, out_dir / "error.png"),
    ]


def write_outputs(
    data: FlightData,
    metrics: Mapping[str, Any],
    out_dir: str | Path,
    *,
    notes: Iterable[str] = (),
) -> None:
    """metrics.json, report.md and plots/*.png into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=False) + "\n")
    extra = {"vo_motion_split": motion_split(data)}
    (out / "extra.json").write_text(json.dumps(extra, indent=2) + "\n")
    (out / "report.md").write_text(report_markdown({**metrics, "extra": extra}, notes=notes))
    write_plots(data, metrics, out / "plots")


# --- recordings ----------------------------------------------------------------------------


def load_recording(path: str | Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """``{key: [(log_time_ns, message)]}`` of an MCAP recording, frames left out (torn tails tolerated).

    The recorder's own reader (services.recorder.mcapio.load_messages), minus ``*/image``.
    """
    from services.recorder.mcapio import load_messages

    return load_messages(path, lambda key: not key.endswith("/image"))


def report_from_recording(
    mcap_path: str | Path,
    out_dir: str | Path,
    scenario: Mapping[str, Any] | str | Path | None = None,
    *,
    vehicle: str = keys.DEFAULT_VEHICLE,
    vo_name: str | None = None,
    timing: Mapping[str, Any] | None = None,
    notes: Iterable[str] = (),
) -> dict[str, Any]:
    """Analyse a recording; write metrics.json, report.md and plots/ into ``out_dir``; return metrics.

    ``scenario``: a scenario dict or file (for the names in metrics.json: scenario,
    estimator, vehicle, trajectory, seed), or None.
    """
    info: dict[str, Any] = {}
    if isinstance(scenario, str | Path):
        import yaml

        p = Path(scenario)
        doc = yaml.safe_load(p.read_text()) or {}
        info = {"scenario": p.stem, **_scenario_info(doc)}
    elif scenario is not None:
        info = _scenario_info(scenario)
        info.setdefault("scenario", scenario.get("name"))
    data = FlightData.from_messages(load_recording(mcap_path), vehicle=vehicle, vo_name=vo_name)
    metrics = analyse(data, info=info, timing=timing)
    write_outputs(data, metrics, out_dir, notes=notes)
    return metrics


def _scenario_info(doc: Mapping[str, Any]) -> dict[str, Any]:
    est = doc.get("estimator")
    if isinstance(est, Mapping):
        est = est.get("name") or est.get("method")
    traj = doc.get("trajectory")
    if isinstance(traj, str):
        traj = Path(traj).stem
    elif isinstance(traj, Mapping):
        traj = traj.get("name") or "inline"
    out = {"estimator": est, "vehicle": doc.get("vehicle"), "trajectory": traj, "seed": doc.get("seed")}
    if doc.get("name"):
        out["scenario"] = doc["name"]
    return out


def matrix_table(results: Sequence[Mapping[str, Any]]) -> str:
    """The comparison of a matrix run.

    Per scenario, the thesis table and the truth table, rows sorted by σ_e like the thesis'.
    """
    by_scn: dict[str, list[Mapping[str, Any]]] = {}
    for m in results:
        by_scn.setdefault(str(m.get("scenario")), []).append(m)
    parts = []
    for scn, rows in by_scn.items():
        rows = sorted(
            rows, key=lambda m: (m["thesis"]["sigma_e_cm"] is None, m["thesis"]["sigma_e_cm"] or 0.0)
        )
        parts += [
            f"## {scn} ({rows[0].get('vehicle')}, {rows[0].get('trajectory')})",
            "",
            thesis_table(rows),
            "",
        ]
        parts += [truth_table(rows), ""]
    return "\n".join(parts)
