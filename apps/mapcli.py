"""``tagvio map info FILE [--json]``, ``tagvio map convert IN OUT`` and ``tagvio map check``.

``tagvio map check RECORDING --map M [--camera C] [--vehicle V] [--estimator E] [--json]``
runs the estimator over a recording (an MCAP, or a CSV of raw corners as ``tagvio
estimate`` reads) and prints, per tag, how often and by how much it disagrees with the
rest, naming moved, duplicated and inconsistent tags with the evidence
(services/estimator/mapcheck.py). Exit 0 when every tag agrees, 3 when a tag is named,
1 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tagvio.errors import TagvioError
from tagvio.tagmap import load_map, map_info, save_map


def main(argv: Sequence[str]) -> int:
    """Parse and run a map subcommand."""
    ap = argparse.ArgumentParser(prog="tagvio map", description="inspect or convert tag maps")
    sub = ap.add_subparsers(dest="cmd", required=True)
    info = sub.add_parser("info", help="count, sizes and extent of a map")
    info.add_argument("file")
    info.add_argument("--json", action="store_true", help="print JSON")
    conv = sub.add_parser("convert", help="write any readable map (seed or native) as a native map")
    conv.add_argument("src")
    conv.add_argument("dst")
    chk = sub.add_parser("check", help="per tag, how often and by how much it disagrees with the rest")
    chk.add_argument("recording", help="MCAP recording or CSV of raw corners (tagvio estimate's input)")
    chk.add_argument("--map", required=True, help="the tag map to check")
    chk.add_argument("--camera", help="camera file (a CSV needs it; an MCAP has its CameraInfo)")
    chk.add_argument("--vehicle", help="vehicle preset or file for T_BC (default: body = camera)")
    chk.add_argument("--estimator", default="multitag", help="method spec (default multitag)")
    chk.add_argument("--dist", type=float, default=0.25, help="disagreement distance, m (default 0.25)")
    chk.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args(list(argv))
    if a.cmd == "check":
        return _check(a)
    if a.cmd == "info":
        summary = map_info(load_map(a.file))
        if a.json:
            print(json.dumps(summary))
        else:
            print(f"{a.file}: {summary['count']} tags of {summary['family']} in frame {summary['frame']}")
            for size, n in summary["by_size"].items():
                print(f"  size {size} m: {n}")
            lo, hi = summary["extent"]
            print(f"  centres x {lo[0]}..{hi[0]}  y {lo[1]}..{hi[1]}  z {lo[2]}..{hi[2]} m")
        return 0
    tag_map = load_map(a.src)
    save_map(tag_map, a.dst)
    print(f"wrote {a.dst}: {len(tag_map)} tags")
    return 0


def _check(a: argparse.Namespace) -> int:
    from services.estimator.cli import estimates
    from services.estimator.mapcheck import check_map
    from tagvio.camera_model import load_camera

    try:
        tag_map = load_map(a.map)
        T_BC = None
        if a.vehicle:
            from tagvio.vehicle import load_vehicle

            T_BC = load_vehicle(a.vehicle).T_BC
        stream = estimates(
            tag_map=tag_map,
            camera=load_camera(a.camera) if a.camera else None,
            detections=Path(a.recording),
            estimator=a.estimator,
            T_BC=T_BC,
        )
        checks = check_map((vp for vp, _, _ in stream), tag_map, dist_m=a.dist)
    except (TagvioError, OSError) as err:
        print(f"tagvio map check: {err}", file=sys.stderr)
        return 1
    rows: list[dict[str, Any]] = [c.to_dict(a.dist) for c in checks]
    named = [r for r in rows if r["verdict"] != "ok"]
    if a.json:
        print(json.dumps({"dist_m": a.dist, "tags": rows}))
    else:
        print(f"{'tag':>6} {'frames':>7} {'disagree':>9} {'median m':>9} {'max m':>8}  verdict")
        for r in rows:
            print(
                f"{r['id']:>6} {r['frames']:>7} {r['disagree']:>9} {r['disagree_median_m']:>9.3f} "
                f"{r['disagree_max_m']:>8.3f}  {r['verdict']}"
            )
        for r in named:
            print(f"tag {r['id']} {r['verdict']}: {r['evidence']}")
        if not named:
            print(f"every tag seen beside another agrees with the rest within {a.dist} m")
    return 3 if named else 0
