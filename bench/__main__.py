"""``make bench``: run every bench/bench_<area>.py, write bench/results.json, print a table.

Each module exposes ``run(quick: bool) -> dict`` (its section of results.json) and
``table(result) -> list[str]`` (lines of the printed table). Timings are medians of
repeated runs measured side by side in one process; the machine is shared and noisy, so
ratios measured together are the figures to quote.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def machine() -> dict[str, object]:
    """Facts about the machine the numbers came from."""
    import cv2

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "platform": platform.platform(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "loadavg_start": [round(x, 2) for x in os.getloadavg()],
    }


def contract(results: dict[str, object]) -> None:
    """Shape results.json to the issue's contract (in place), keeping each area's own figures.

    ``detector.ratio`` is the service over bare pupil-apriltags (the area's own core over
    bare ratio is kept as ``core_ratio``); ``pipeline`` has the 20 Hz run at its top level
    (bench_pipeline does that itself); ``estimator`` is already ``{method: {"5", "30", "100"}}``.
    """
    det = results.get("detector")
    if isinstance(det, dict) and "service_ms_p50" in det and "bare_ms_p50" in det and "core_ratio" not in det:
        det["core_ratio"] = det.get("ratio")
        det["ratio"] = det["service_ms_p50"] / det["bare_ms_p50"]
    machine = results.get("machine")
    if isinstance(machine, dict):
        machine["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]


def main(argv: list[str] | None = None) -> int:
    """Run the selected benchmarks."""
    ap = argparse.ArgumentParser(prog="make bench")
    ap.add_argument("--only", action="append", help="area to run (default: all)")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--out", default=str(HERE / "results.json"), help="with --only: updated, not replaced")
    a = ap.parse_args(argv)
    areas = sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    if a.only:
        areas = [x for x in areas if x in a.only]
    results: dict[str, object] = {"machine": machine()}
    lines: list[str] = []
    failed = []
    for area in areas:
        mod = importlib.import_module(f"bench.bench_{area}")
        print(f"== {area}", file=sys.stderr, flush=True)
        try:
            res = mod.run(quick=a.quick)
        except Exception:
            traceback.print_exc()
            failed.append(area)
            continue
        results[area] = res
        lines += [f"## {area}", *mod.table(res), ""]
    contract(results)
    out = Path(a.out)
    if a.only and out.exists():
        # some areas re-run: keep the other areas' figures, each with the machine facts of its run
        merged = json.loads(out.read_text())
        for area in results.keys() - {"machine"}:
            merged[area] = {**results[area], "machine": results["machine"]}
        results = merged
    out.write_text(json.dumps(results, indent=2) + "\n")
    print("\n".join(lines))
    print(f"results: {a.out}")
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
