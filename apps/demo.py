"""``tagvio demo`` (what ``make demo`` runs): fly the simulated square through the live stack.

1. ``tagvio up --profile sim`` (configs/stack/sim.yaml): router, simulated vehicle and
   autopilot, synthetic camera, detector, estimator, px4bridge, offboard flying the
   scenario's trajectory, the recorder writing ``recording.mcap`` and viz saving ``viz.rrd``,
   all into ``runs/demo-<time>/``; it ends by itself when offboard has finished (exit 0).
2. ``apps.analysis.report_from_recording(recording, out, scenario)`` writes metrics.json,
   report.md and plots/ next to the recording.
3. It prints where the report and the .rrd are.

Whatever is not built yet is said, not faked: missing services are listed and skipped; if
offboard is missing the stack runs for ``--partial-s`` seconds only; if the recording, the
analysis module or the .rrd is missing, the demo says so and exits 1. ``--report-only DIR``
analyses an existing ``DIR/recording.mcap`` (e.g. after ``docker compose up``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from apps.experiment.scenario import load_scenario
from apps.experiment.stackset import scenario_sets, set_args
from apps.up import REPO, STACK_DIR, Stack, Supervisor, load_stack, service_exists
from tagvio.config import read_yaml

DEFAULT_SCENARIO = REPO / "configs" / "scenarios" / "qr01-square.yaml"


def apply_overrides(stack: Stack, sets: dict[str, dict[str, Any]]) -> Stack:
    """The stack with ``--set key=value`` appended to each named service."""
    out = [replace(s, args=(*s.args, *set_args(sets.get(s.service, {})))) for s in stack.services]
    return replace(stack, services=tuple(out))


def report(out_dir: Path, scenario: Path | None) -> tuple[Path | None, list[str]]:
    """Run the analysis on ``out_dir/recording.mcap``; (report path or None, what is missing)."""
    missing: list[str] = []
    rec = out_dir / "recording.mcap"
    if not rec.exists() or rec.stat().st_size == 0:
        missing.append(f"no recording at {rec} (recorder not built or recorded nothing)")
        return None, missing
    try:
        analysis: Any = importlib.import_module("apps.analysis")
        fn = analysis.report_from_recording
    except (ModuleNotFoundError, AttributeError):
        missing.append("apps.analysis.report_from_recording is not built yet: no report")
        return None, missing
    metrics = fn(rec, out_dir, scenario)
    rep = out_dir / "report.md"
    if not rep.exists():
        missing.append(f"the analysis ran but wrote no {rep}")
        return None, missing
    poses = metrics.get("poses") if isinstance(metrics, dict) else None
    if not poses:
        missing.append(
            f"no valid vision pose in the recording ({metrics.get('frames')} frames): the vehicle could not "
            "localise, so it did not fly; the report shows that flight as it was"
        )
    missing += flight_check(analysis.load_recording(rec))
    return rep, missing


def flight_check(recording: dict[str, list[tuple[int, dict[str, Any]]]], vehicle: str = "uav0") -> list[str]:
    """Did the simulated vehicle arm and take off? Problems found, as sentences (empty: it flew).

    Reads the simulator's Truth (armed flag, altitude; z is down) and how far its stamps
    trailed the recorder's clock (a simulator that cannot keep real time makes every
    vision pose stale at px4bridge, so the vehicle never gets a position to arm with).
    """
    from tagvio import keys

    truth = recording.get(keys.truth(vehicle), [])
    if not truth:
        return ["no simulator truth in the recording: cannot tell whether the vehicle flew"]
    armed = any(m.get("armed") for _, m in truth)
    height = max(-float(m["p"][2]) for _, m in truth)
    lag_s = float(np.median([(t - m["stamp_ns"]) / 1e9 for t, m in truth]))
    print(
        f"flight:    armed {armed}, max height {height:.2f} m, sim clock {lag_s:.2f} s behind real time (median)"
    )
    if armed and height > 0.2:
        return []
    why = f"the vehicle never {'took off' if armed else 'armed'} (max height {height:.2f} m)"
    if lag_s > 0.25:
        why += (
            f"; the simulator ran {lag_s:.1f} s behind real time (machine too busy?), so vision poses were"
            " stale at px4bridge"
        )
    return [why]


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options of ``tagvio demo``."""
    ap = argparse.ArgumentParser(prog="tagvio demo", description="fly the simulated square and report")
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario file (DESIGN.md section 5)")
    ap.add_argument("--out", help="output directory (default runs/demo-<time>)")
    ap.add_argument(
        "--stack", default=str(STACK_DIR / "sim.yaml"), help="stack file (default the sim profile)"
    )
    ap.add_argument("--router", help="router endpoint (default the stack's, tcp/127.0.0.1:7447)")
    ap.add_argument("--timeout", type=float, help="stop the flight after this many seconds")
    ap.add_argument(
        "--partial-s", type=float, default=20.0, help="run time when offboard is missing (default 20 s)"
    )
    ap.add_argument("--report-only", metavar="DIR", help="only analyse DIR/recording.mcap")
    ap.add_argument(
        "--autopilot",
        choices=("sim", "px4-sitl"),
        default="sim",
        help="sim: our simulator (the stack); px4-sitl: real PX4 SITL from PX4_SITL_DIR (the live runner)",
    )
    return ap.parse_args(list(argv))


def px4_demo(a: argparse.Namespace) -> int:
    """The demo on PX4 SITL: the scenario through the live runner's px4-sitl backend, with a .rrd."""
    from apps.experiment.live import run_live
    from apps.experiment.scenario import load_scenario

    out = Path(a.out).resolve() if a.out else REPO / "runs" / time.strftime("demo-px4-%Y%m%d-%H%M%S")
    print(f"tagvio demo: {Path(a.scenario).name} on PX4 SITL -> {out}", flush=True)
    m = run_live(load_scenario(a.scenario), out, rrd=True, autopilot="px4-sitl")
    print("")
    print(f"output:    {out}")
    print(f"recording: {out / 'recording.mcap'}")
    print(f"report:    {out / 'report.md'}")
    print(f"rerun:     {out / 'viz.rrd'}   (view: rerun {out / 'viz.rrd'})")
    print(f"PX4 ULog:  {out / 'px4.ulg'}")
    print(
        json.dumps(
            {"ekf": m["ekf"], "sigma_e_cm": m["thesis"]["sigma_e_cm"], "px4": m["px4"].get("ekf_vs_truth")}
        )
    )
    return 0


def main(argv: Sequence[str]) -> int:
    """``tagvio demo``: 0 when the flight, the report and the .rrd all exist; 1 otherwise."""
    a = parse_args(argv)
    if a.autopilot == "px4-sitl":
        return px4_demo(a)
    scen_path: Path | None = Path(a.scenario).resolve()
    missing: list[str] = []
    scenario: dict[str, Any] = {}
    if scen_path is not None and scen_path.exists():
        scenario = read_yaml(scen_path, "scenario")
    else:
        missing.append(f"scenario {a.scenario} not found: flying the stack's default trajectory")
        scen_path = None
    if a.report_only:
        out = Path(a.report_only).resolve()
    else:
        out = Path(a.out).resolve() if a.out else REPO / "runs" / time.strftime("demo-%Y%m%d-%H%M%S")
        out.mkdir(parents=True, exist_ok=True)
        stack = load_stack(Path(a.stack).resolve(), out=str(out), router=a.router)
        if scen_path is not None:
            sets, dropped = scenario_sets(load_scenario(scen_path), out)
            stack = apply_overrides(stack, sets)
            if dropped:
                print(
                    f"tagvio demo: scenario keys no service takes (ignored): {', '.join(dropped)}", flush=True
                )
        absent = [s.name for s in stack.services if not s.command and not service_exists(s.service)]
        missing += [f"service {n} is not built yet (services/{n}/service.py): skipped" for n in absent]
        if a.timeout is not None:
            stack = replace(stack, timeout_s=a.timeout)
        if stack.until_exit in absent:
            missing.append(
                f"{stack.until_exit} is missing, so nothing ends the flight: running {a.partial_s:.0f} s"
            )
            stack = replace(stack, until_exit=None, timeout_s=a.partial_s)
        print(f"tagvio demo: {scenario.get('name', 'default')} -> {out}", flush=True)
        code = Supervisor(stack).run()
        if code != 0:
            missing.append(f"the stack stopped with an error (exit code {code}); see the log above")
    rep, more = report(out, scen_path)
    missing += more
    rrd = out / "viz.rrd"
    if not rrd.exists():
        missing.append(f"no .rrd at {rrd} (viz not built or saved nothing)")
    print("")
    print(f"output:    {out}")
    if (out / "recording.mcap").exists():
        print(f"recording: {out / 'recording.mcap'}")
    if rep is not None:
        print(f"report:    {rep}")
    if rrd.exists():
        print(f"rerun:     {rrd}   (view: rerun {rrd})")
    if missing:
        print("incomplete demo:")
        for m in missing:
            print(f"  - {m}")
        return 1
    return 0
