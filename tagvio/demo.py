"""``tagvio demo`` (what ``make demo`` runs): fly the simulated square through the live stack.

1. ``tagvio up --profile sim`` (configs/stack/sim.yaml): router, simulated vehicle and
   autopilot, synthetic camera, detector, estimator, px4bridge, offboard flying the
   scenario's trajectory, the recorder writing ``recording.mcap`` and viz saving ``viz.rrd``,
   all into ``runs/demo-<time>/``; it ends by itself when offboard has finished (exit 0).
2. ``tagvio.analysis.report_from_recording(recording, out, scenario)`` writes metrics.json,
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
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import yaml

from tagvio.errors import ConfigError
from tagvio.up import REPO, STACK_DIR, ServiceSpec, Stack, Supervisor, load_stack, service_exists

DEFAULT_SCENARIO = REPO / "configs" / "scenarios" / "qr01-square.yaml"
# scenario camera fields the camera service takes as config keys of the same name
_CAMERA_KEYS = (
    "rate_hz",
    "exposure_s",
    "noise_sigma",
    "shot_noise",
    "vignetting",
    "gain_jitter",
    "rolling_shutter_s",
)


def _read_scenario(path: Path) -> dict[str, Any]:
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except OSError as err:
        raise ConfigError(f"{path}: cannot read scenario: {err.strerror}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: a scenario is a YAML mapping (DESIGN.md section 5)")
    return doc


def _with_args(spec: ServiceSpec, extra: Sequence[str]) -> ServiceSpec:
    return replace(spec, args=(*spec.args, *extra))


def apply_scenario(stack: Stack, scenario: dict[str, Any]) -> Stack:
    """The sim stack with the scenario applied.

    Trajectory (offboard), vehicle and seed (sim), map, vehicle, seed and image effects
    (camera), map (detector, viz), map and estimator name (estimator; a mapping-form
    estimator is left to the stack's default).
    """
    out = []
    for s in stack.services:
        if s.service == "offboard" and scenario.get("trajectory"):
            s = _with_args(s, ["--set", f"trajectory={scenario['trajectory']}"])
        if s.service == "camera":
            cam = scenario.get("camera") or {}
            extra = [f"{k}={cam[k]}" for k in _CAMERA_KEYS if k in cam]
            extra += [f"{k}={scenario[k]}" for k in ("map", "vehicle", "seed") if scenario.get(k) is not None]
            s = _with_args(s, [x for kv in extra for x in ("--set", kv)])
        if s.service == "detector" and scenario.get("map"):
            s = _with_args(s, ["--set", f"map={scenario['map']}"])
        if s.service == "estimator":
            est = scenario.get("estimator")
            extra = [f"map={scenario['map']}"] if scenario.get("map") else []
            if isinstance(est, str):
                extra.append(f"estimator={est}")
            s = _with_args(s, [x for kv in extra for x in ("--set", kv)])
        if s.service == "viz" and scenario.get("map"):
            s = _with_args(s, ["--set", f"map_path={scenario['map']}"])
        if s.service == "sim":
            extra = []
            if scenario.get("vehicle"):
                extra += ["--set", f"vehicle={scenario['vehicle']}"]
            if scenario.get("seed") is not None:
                extra += ["--set", f"seed={scenario['seed']}"]
            s = _with_args(s, extra)
        out.append(s)
    return replace(stack, services=tuple(out))


def report(out_dir: Path, scenario: Path | None) -> tuple[Path | None, list[str]]:
    """Run the analysis on ``out_dir/recording.mcap``; (report path or None, what is missing)."""
    missing: list[str] = []
    rec = out_dir / "recording.mcap"
    if not rec.exists() or rec.stat().st_size == 0:
        missing.append(f"no recording at {rec} (recorder not built or recorded nothing)")
        return None, missing
    try:
        analysis: Any = importlib.import_module("tagvio.analysis")
        fn = analysis.report_from_recording
    except (ModuleNotFoundError, AttributeError):
        missing.append("tagvio.analysis.report_from_recording is not built yet: no report")
        return None, missing
    fn(rec, out_dir, scenario)
    rep = out_dir / "report.md"
    if not rep.exists():
        missing.append(f"the analysis ran but wrote no {rep}")
        return None, missing
    return rep, missing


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
    return ap.parse_args(list(argv))


def main(argv: Sequence[str]) -> int:
    """``tagvio demo``: 0 when the flight, the report and the .rrd all exist; 1 otherwise."""
    a = parse_args(argv)
    scen_path: Path | None = Path(a.scenario).resolve()
    missing: list[str] = []
    scenario: dict[str, Any] = {}
    if scen_path is not None and scen_path.exists():
        scenario = _read_scenario(scen_path)
    else:
        missing.append(f"scenario {a.scenario} not found: flying the stack's default trajectory")
        scen_path = None
    if a.report_only:
        out = Path(a.report_only).resolve()
    else:
        out = Path(a.out).resolve() if a.out else REPO / "runs" / time.strftime("demo-%Y%m%d-%H%M%S")
        out.mkdir(parents=True, exist_ok=True)
        stack = apply_scenario(load_stack(Path(a.stack).resolve(), out=str(out), router=a.router), scenario)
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
