"""``tagvio experiment``: closed-loop simulated flights and their analysis (DESIGN.md section 5).

::

    tagvio experiment SCENARIO.yaml --out DIR [--estimator NAME] [--seed N] [--lockstep|--live] [--rrd]
    tagvio experiment [SCENARIO.yaml ...] --matrix --out DIR [--estimators jbo,iqr+fir,...] [--jobs N]
    tagvio experiment SCENARIO.yaml --replay RECORDING --estimator NAME --out DIR [--rate R]
    tagvio experiment SCENARIO.yaml --autopilot px4-sitl --out DIR [--px4-params F] [--px4-set N=V ...]
        [--transport mavlink|zenoh]
    tagvio experiment SCENARIO.yaml --autopilot px4-hil --out DIR [--px4-params F] [--px4-set N=V ...]

writes into DIR: metrics.json (exactly the keys of DESIGN.md section 5), report.md (the
thesis-style table and the truth metrics), plots/*.png, recording.mcap, timing.json (wall
and compute times) and viz.rrd with ``--rrd``. ``--matrix`` flies every estimator on every
scenario (default: the four thesis cases in configs/scenarios) into DIR/<scenario>/<estimator>/
and writes DIR/matrix.md and DIR/matrix.json. A single run exits 1, with the cause and the
fix, when the vehicle never armed, never left the ground or had no vision pose
(flightcheck.py).

Lockstep (default): one process, simulated clock, deterministic for a seed (see
lockstep.py). Live: the real services as processes over Zenoh (a private router) and
MAVLink (UDP on loopback) in real time, recorded by the recorder service and analysed from
the recording (see live.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from apps.experiment.scenario import REPO, Scenario, load_scenario
from tagvio.errors import ConfigError

__all__ = ["MATRIX_ESTIMATORS", "THESIS_SCENARIOS", "main", "run_one"]

log = logging.getLogger("apps.experiment")

MATRIX_ESTIMATORS = ("jbo", "jbo+fir", "euc", "euc+fir", "iqr", "iqr+fir", "multitag")
THESIS_SCENARIOS = tuple(
    str(REPO / "configs" / "scenarios" / f"{v}-{t}.yaml")
    for v in ("qr01", "hr01")
    for t in ("square", "step")
)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options."""
    ap = argparse.ArgumentParser(prog="tagvio experiment", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="*", help="scenario file(s) (DESIGN.md section 5)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument(
        "--estimator", help="estimator name (overrides the scenario's): jbo, iqr+fir, multitag, ..."
    )
    ap.add_argument("--seed", type=int, help="seed (overrides the scenario's)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help="one process, simulated clock (default)")
    mode.add_argument("--live", action="store_true", help="real processes over Zenoh and MAVLink, real time")
    ap.add_argument(
        "--autopilot",
        choices=("sim", "px4-sitl", "px4-hil"),
        default="sim",
        help="sim: our simulator; px4-sitl: PX4 SITL's SIH from PX4_SITL_DIR (live only); "
        "px4-hil: PX4 SITL flying our simulated vehicle (simulator_mavlink, lockstep only)",
    )
    ap.add_argument(
        "--px4-params", help="PX4 .params file (default configs/px4/<vehicle>-sih.params, -hil for px4-hil)"
    )
    ap.add_argument(
        "--transport",
        choices=("mavlink", "zenoh"),
        help="px4bridge transport (overrides the scenario's px4bridge.transport; zenoh: PX4's own Zenoh)",
    )
    ap.add_argument(
        "--px4-set", action="append", default=[], metavar="NAME=VALUE", help="PX4 parameter override"
    )
    ap.add_argument("--rrd", action="store_true", help="also write viz.rrd (Rerun)")
    ap.add_argument("--record-images", action="store_true", help="record camera frames too (large)")
    ap.add_argument("--matrix", action="store_true", help="every estimator on every scenario, one table")
    ap.add_argument(
        "--estimators", help=f"matrix estimators, comma-separated (default {','.join(MATRIX_ESTIMATORS)})"
    )
    ap.add_argument("--jobs", type=int, default=1, help="matrix runs in parallel (processes)")
    ap.add_argument("--table", action="store_true", help="only rebuild DIR/matrix.md from the runs in DIR")
    ap.add_argument("--progress", action="store_true", help="log the simulated time every 10 s")
    ap.add_argument(
        "--replay",
        metavar="RECORDING",
        help="re-estimate RECORDING: replay it without vo/** into a fresh --estimator process, analyse",
    )
    ap.add_argument("--rate", type=float, default=1.0, help="--replay speed (0 = as fast as possible)")
    return ap.parse_args(list(argv))


def run_one(
    scn: Scenario,
    out: Path,
    *,
    live: bool = False,
    rrd: bool = False,
    record_images: bool = False,
    progress: bool = False,
    autopilot: str = "sim",
    px4_params: str | None = None,
    px4_set: Sequence[str] = (),
) -> dict[str, Any]:
    """Fly one scenario (lockstep or live; px4-sitl is always live, px4-hil lockstep) into ``out``; its metrics."""
    if live and autopilot == "px4-hil":
        raise ConfigError("--autopilot px4-hil runs in lockstep only (drop --live; px4-sitl is the live PX4)")
    if autopilot != "px4-sitl" and scn.px4bridge.get("transport", "mavlink") != "mavlink":
        raise ConfigError(
            f"{scn.path}: px4bridge transport {scn.px4bridge['transport']!r} needs --autopilot px4-sitl"
            " (PX4's own Zenoh module); our sim and px4-hil speak MAVLink"
        )
    if live or autopilot == "px4-sitl":
        from apps.experiment.live import run_live

        if scn.estimator_map or scn.extra_tags:
            raise ConfigError(
                f"{scn.path}: estimator_map and extra_tags are for lockstep runs (the live services load map)"
            )
        return run_live(
            scn,
            out,
            rrd=rrd,
            record_images=record_images,
            autopilot=autopilot,
            px4_params=Path(px4_params) if px4_params else None,
            px4_set=px4_set,
        )
    if scn.faults:
        raise ConfigError(f"{scn.path}: faults kill processes: run it with --live (lockstep has none)")
    from apps.experiment.lockstep import run_lockstep

    flight_cls = None
    if autopilot == "px4-hil":
        from apps.experiment.px4hil import hil_flight

        flight_cls = hil_flight(Path(px4_params) if px4_params else None, tuple(px4_set))
    res = run_lockstep(
        scn, out, rrd=rrd, record_images=record_images, progress=progress, flight_cls=flight_cls
    )
    log.info(
        "%s / %s: sigma_e %s cm, VO RMSE %s m, %.1f s sim in %.1f s wall",
        scn.name,
        scn.estimator_name,
        res.metrics["thesis"]["sigma_e_cm"],
        res.metrics["vo"]["rmse_m"],
        res.sim_s,
        res.wall_s,
    )
    return res.metrics


def _matrix_job(args: tuple[str, str, int | None, str, bool]) -> dict[str, Any]:
    path, est, seed, out, live = args
    scn = load_scenario(path)
    scn = scn.with_(estimator=est, **({"seed": seed} if seed is not None else {}))
    done = Path(out) / "metrics.json"
    if done.exists():  # resume an interrupted matrix
        cached: dict[str, Any] = json.loads(done.read_text())
        if cached.get("estimator") == est and cached.get("seed") == scn.seed:
            return cached
    try:
        return with_extra(run_one(scn, Path(out), live=live), Path(out))
    except Exception as err:  # one failed flight must not lose the others
        log.exception("%s / %s failed", scn.name, est)
        return {**scn.info(), "error": f"{type(err).__name__}: {err}"}


def with_extra(metrics: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """Metrics plus ``extra`` (extra.json, or computed from the run's recording) for the tables."""
    from apps import analysis

    f = run_dir / "extra.json"
    if f.exists():
        extra = json.loads(f.read_text())
    else:
        data = analysis.FlightData.from_messages(analysis.load_recording(run_dir / "recording.mcap"))
        extra = {"vo_motion_split": analysis.motion_split(data)}
        f.write_text(json.dumps(extra, indent=2) + "\n")
    return {**metrics, "extra": extra}


def write_matrix(out: Path, results: Sequence[dict[str, Any]]) -> str:
    """matrix.json and matrix.md of some results; returns the markdown."""
    from apps.analysis import matrix_table

    out.mkdir(parents=True, exist_ok=True)
    (out / "matrix.json").write_text(json.dumps(list(results), indent=2) + "\n")
    ok = [r for r in results if "error" not in r]
    failed = [f"- {r['scenario']} / {r['estimator']}: {r['error']}" for r in results if "error" in r]
    text = "# Estimator matrix\n\n" + matrix_table(ok) + "\n"
    if failed:
        text += "\n## Failed runs\n\n" + "\n".join(failed) + "\n"
    (out / "matrix.md").write_text(text)
    return text


def table_from_runs(out: Path) -> str:
    """Rebuild matrix.md from the run directories under ``out`` (``--table``)."""
    results = []
    for f in sorted(out.glob("*/*/metrics.json")):
        results.append(with_extra(json.loads(f.read_text()), f.parent))
    return write_matrix(out, results)


def run_matrix(
    paths: Sequence[str], out: Path, estimators: Sequence[str], *, seed: int | None, jobs: int, live: bool
) -> list[dict[str, Any]]:
    """Every estimator on every scenario; writes matrix.md and matrix.json into ``out``."""
    jobs_args = []
    for path in paths:
        name = load_scenario(path).name
        for est in estimators:
            jobs_args.append((path, est, seed, str(out / name / est.replace("+", "_")), live))
    if jobs > 1 and not live:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs) as pool:
            results = pool.map(_matrix_job, jobs_args, chunksize=1)
    else:
        results = [_matrix_job(a) for a in jobs_args]
    write_matrix(out, results)
    return results


def main(argv: Sequence[str]) -> int:
    """Entry point of ``tagvio experiment``."""
    a = parse_args(argv)
    out = Path(a.out)
    if a.table:
        print(table_from_runs(out))
        return 0
    if a.matrix:
        paths = a.scenarios or list(THESIS_SCENARIOS)
        ests = a.estimators.split(",") if a.estimators else list(MATRIX_ESTIMATORS)
        results = run_matrix(paths, out, ests, seed=a.seed, jobs=a.jobs, live=a.live)
        print((out / "matrix.md").read_text())
        return 0 if results else 1
    if len(a.scenarios) != 1:
        print("tagvio experiment: give one SCENARIO.yaml (or --matrix)", file=sys.stderr)
        return 2
    scn = load_scenario(a.scenarios[0])
    if a.estimator:
        scn = scn.with_(estimator=a.estimator)
    if a.seed is not None:
        scn = scn.with_(seed=a.seed)
    if a.transport:
        scn = scn.with_(px4bridge={**scn.px4bridge, "transport": a.transport})
    if a.replay:
        from apps.experiment.live import run_replay

        metrics = run_replay(scn, a.replay, out, rate=a.rate)
        print(json.dumps({"vo": metrics["vo"], "availability": metrics["availability"]}))
        return 0
    metrics = run_one(
        scn,
        out,
        live=a.live,
        rrd=a.rrd,
        record_images=a.record_images,
        progress=a.progress,
        autopilot=a.autopilot,
        px4_params=a.px4_params,
        px4_set=a.px4_set,
    )
    print(
        json.dumps(
            {k: metrics[k] for k in ("availability", "vo", "ekf")}
            | {"thesis_sigma_e_cm": metrics["thesis"]["sigma_e_cm"]}
            | (
                {"px4": {k: metrics["px4"].get(k) for k in ("hover_p2p_cm", "ekf_vs_truth")}}
                if "px4" in metrics
                else {}
            )
        )
    )
    failure = _flight_failure(scn, out, metrics)
    if failure:
        print(failure, file=sys.stderr)
        return 1
    return 0


def _flight_failure(scn: Scenario, out: Path, metrics: dict[str, Any]) -> str | None:
    """flightcheck.flight_failure of the run in ``out`` (its recording's simulator truth)."""
    from apps.analysis import load_recording
    from apps.experiment.flightcheck import flight_failure
    from tagvio import keys

    truth = [m for _, m in load_recording(out / "recording.mcap").get(keys.truth(), [])]
    return flight_failure(scn.name, metrics, truth)
