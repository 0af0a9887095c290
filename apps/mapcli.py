"""``tagvio map info|convert|check|refine|diff|misprint``.

``info FILE [--json]``, ``convert IN OUT``, ``check RECORDING --map M [--camera C] [--vehicle V]
[--estimator E] [--json]`` (per tag, how often and by how much it disagrees with the rest,
services/estimator/mapcheck.py; exit 0 when every tag agrees, 3 when a tag is named),
``refine RECORDING --map NOMINAL --out REFINED [--camera C] [--max-frames N]``
(apps/maprefine.py), ``diff A B [--align] [--png OUT] [--json]`` (apps/mapdiff.py),
``misprint SRC DST`` (a sheeted map as laid, for simulations). Bad input: exit 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tagvio.errors import TagvioError
from tagvio.tagmap import Tag, build_map, load_map, load_map_doc, map_info, save_map


def _refine_args(ref: argparse.ArgumentParser) -> None:
    """The arguments of ``tagvio map refine``."""
    ref.add_argument("recording", type=Path)
    ref.add_argument(
        "--map", type=Path, required=True, help="the nominal map (its prior and sheets blocks are used)"
    )
    ref.add_argument(
        "--out", type=Path, required=True, help="the refined map (reports and PNG written beside it)"
    )
    ref.add_argument(
        "--camera", type=Path, help="camera file (required for a CSV; default: the MCAP's CameraInfo)"
    )
    ref.add_argument("--max-frames", type=int, default=600, help="frames used at most (0 = no limit)")
    ref.add_argument(
        "--even",
        action="store_true",
        help="spread --max-frames evenly in time instead of choosing the frames with new views",
    )
    ref.add_argument(
        "--min-interval",
        type=float,
        default=0.0,
        help="read a frame at most every S seconds, skipping the others undecoded (default 0: all)",
    )
    ref.add_argument("--loss", choices=("huber", "cauchy"), default="huber")
    ref.add_argument(
        "--moved-sigmas", type=float, default=5.0, help="a tag this many prior sigmas off is moved"
    )
    ref.add_argument(
        "--corner-bias",
        action="store_true",
        help="also estimate the detector's outward corner bias (px; needs several tag sizes in view)",
    )
    ref.add_argument(
        "--border-margin",
        type=float,
        default=0.2,
        help="leave out tags with a corner nearer the image border than this many tag widths (default 0.2; 0: none)",
    )


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="tagvio map", description="inspect, convert, refine or compare tag maps"
    )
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
    _refine_args(
        sub.add_parser("refine", help="refine a map's tag poses from a recorded flight (MCAP or corner CSV)")
    )
    mis = sub.add_parser("misprint", help="simulate laying a sheeted map: shift/rotate each sheet, scale one")
    mis.add_argument("src", type=Path, help="a map with a sheets block (tagvio mapgen --sheet)")
    mis.add_argument("dst", type=Path)
    mis.add_argument("--seed", type=int, default=1)
    mis.add_argument("--shift-mm", default="2,10", help="sheet shift range, mm (default 2,10)")
    mis.add_argument(
        "--rotation-deg", type=float, default=0.5, help="sheet rotation up to +-this (default 0.5)"
    )
    mis.add_argument("--scaled-sheet", help="this sheet is also printed --scale times too large")
    mis.add_argument("--scale", type=float, default=1.005)
    mis.epilog = (
        "A sheet with its own sigmas in SRC's prior block (a measured anchor, tagvio mapgen "
        "--anchor-sheet) is laid at its place up to those sigmas (normal per axis) instead."
    )
    diff = sub.add_parser("diff", help="per-tag differences B - A as a table and a picture")
    diff.add_argument("a", type=Path)
    diff.add_argument("b", type=Path)
    diff.add_argument("--png", type=Path, help="write the picture here")
    diff.add_argument("--json", action="store_true", help="print JSON rows and summary")
    diff.add_argument(
        "--align",
        action="store_true",
        help="first move B rigidly onto A (best fit: compares shapes, not frames)",
    )
    return ap


def main(argv: Sequence[str]) -> int:
    """Parse and run a map subcommand; bad input -> a message and exit 1."""
    a = _parser().parse_args(list(argv))
    if a.cmd == "check":
        return _check(a)
    try:
        return _run(a)
    except (TagvioError, OSError) as err:
        print(f"tagvio map {a.cmd}: {err}", file=sys.stderr)
        return 1


def _run(a: argparse.Namespace) -> int:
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
    if a.cmd == "convert":
        tag_map, extra = load_map_doc(a.src)
        save_map(tag_map, a.dst, extra)
        print(f"wrote {a.dst}: {len(tag_map)} tags")
        return 0
    if a.cmd == "refine":
        from apps.maprefine import run
        from services.estimator.maprefine import RefineOptions

        opts = RefineOptions(
            max_frames=a.max_frames,
            keyframes=not a.even,
            min_interval_s=a.min_interval,
            loss=a.loss,
            moved_sigmas=a.moved_sigmas,
            corner_bias=a.corner_bias,
            border_margin=a.border_margin,
        )
        run(a.recording, a.map, a.out, a.camera, opts)
        return 0
    if a.cmd == "misprint":
        return _misprint(a)
    return _diff(a)


def _misprint(a: argparse.Namespace) -> int:
    import math

    import numpy as np

    from services.estimator.maprefine import prior_from_doc
    from tagvio.mapsheets import misprint

    m, extra = load_map_doc(a.src)
    prior = prior_from_doc(extra, m, str(a.src))
    sheets = prior.sheets
    if not sheets:
        raise TagvioError(f"{a.src}: no sheets block (make the map with tagvio mapgen --sheet)")
    anchors = {n: (s.position_m, math.degrees(s.rotation_rad)) for n, s in prior.sheet_sigmas.items()}
    lo, hi = (float(v) * 1e-3 for v in a.shift_mm.split(","))
    laid, applied = misprint(
        m,
        sheets,
        np.random.default_rng(a.seed),
        shift_m=(lo, hi),
        rotation_deg=a.rotation_deg,
        scaled=a.scaled_sheet,
        scale=a.scale,
        anchors=anchors,
    )
    save_map(laid, a.dst, {"sheets": extra["sheets"]})
    a.dst.with_suffix(".sheets.json").write_text(json.dumps(applied, indent=1) + "\n")
    told = "".join(
        f"; {n} anchored: laid {applied[n]['dx_m'] * 1e3:+.3f}, {applied[n]['dy_m'] * 1e3:+.3f} mm, "
        f"{applied[n]['rot_deg']:+.4f} deg off (measurement sigma {sp * 1e3:g} mm / {sr:g} deg)"
        for n, (sp, sr) in sorted(anchors.items())
    )
    print(
        f"wrote {a.dst} ({len(sheets)} sheets moved; the errors applied in {a.dst.with_suffix('.sheets.json')})"
        + told
    )
    return 0


def _diff(a: argparse.Namespace) -> int:
    import math

    import numpy as np

    from apps.mapdiff import diff_rows, format_table, gauge, plot_diff, summary
    from tagvio.geometry import rotation_angle
    from tagvio.mapsheets import sheets_from_doc

    A, extra = load_map_doc(a.a)
    B = load_map(a.b)
    T = gauge(A, B) if a.align else None
    if T is not None:
        B = build_map(
            [Tag(t.id, t.size, T @ t.T_WA) for t in B],
            family=B.family,
            frame=B.frame,
            source=f"{a.b} aligned",
        )
    rows = diff_rows(A, B)
    summ = summary(rows, A, B)
    if a.png:
        sheets = sheets_from_doc(extra.get("sheets"), str(a.a), A.ids())
        plot_diff(A, B, a.png, title=f"{a.b.name} - {a.a.name}", sheets=sheets)
    if T is not None:
        summ["aligned"] = {
            "shift_mm": [round(float(v) * 1e3, 4) for v in T[:3, 3]],
            "rotation_deg": round(math.degrees(rotation_angle(np.eye(3), T[:3, :3])), 5),
        }
    if a.json:
        print(json.dumps({"summary": summ, "tags": rows}))
        return 0
    print(format_table(rows))
    print(
        f"{summ['common']} common tags ({summ['only_a']} only in A, {summ['only_b']} only in B): "
        f"shift RMS {summ['rms_mm']:.3f} mm, max {summ['max_mm']:.3f} mm; rotation RMS {summ['rms_deg']:.4f} deg, "
        f"max {summ['max_deg']:.4f} deg" + (f"; picture {a.png}" if a.png else "")
    )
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
