"""``tagvio map refine RECORDING --map NOMINAL --out REFINED [--camera C]``: the program.

It wraps services/estimator/maprefine.py (the solver).

RECORDING is our MCAP (its Detections and, without --camera, its CameraInfo) or a corner CSV
as ``tagvio estimate`` reads it (``stamp_ns,tag_id,c0x,...,c3y``, raw pixels; --camera
required). Writes REFINED (a native map: the refined tags, the nominal map's prior and
sheets, a ``provenance`` block), and beside it ``<stem>.report.json``, ``<stem>.report.md``
and ``<stem>.png`` (the map coloured by correction). Progress and the report's summary go
to the terminal.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np

from apps.mapdiff import diff_rows, format_table, plot_diff
from services.estimator.cli import InputError, read_corner_csv, read_mcap
from services.estimator.detections import make_assembler
from services.estimator.maprefine import (
    Frames,
    MapPrior,
    RefineOptions,
    RefineResult,
    prior_from_doc,
    prior_to_doc,
    refine,
)
from tagvio.camera_model import CameraModel, load_camera
from tagvio.tagmap import TagMap, load_map_doc, save_map


def read_recording(
    path: Path, tag_map: TagMap, camera: CameraModel | None, interval_s: float = 0.0
) -> tuple[Frames, list[dict[str, Any]], CameraModel]:
    """(raw corners per frame, the frames as Detections, the camera) of an MCAP or corner CSV.

    ``interval_s``: frames closer in time than this to the previous frame kept are skipped
    (an MCAP's undecoded): the keyframe choice needs no two frames 50 ms apart.
    """
    gap = int(interval_s * 1e9)
    if path.suffix.lower() == ".mcap":
        events, cam_rec = read_mcap(path, gap)
        camera = camera or cam_rec
        if camera is None:
            raise InputError(f"{path}: no CameraInfo in the recording; give --camera")
        dets = [m for k, m in events if k == "det"]
        frames = [
            (
                int(d["stamp_ns"]),
                [(int(t["id"]), np.asarray(t["corners_px"], dtype=np.float64)) for t in d["tags"]],
            )
            for d in dets
        ]
        return frames, dets, camera
    if camera is None:
        raise InputError("a CSV of raw corners needs --camera")
    frames, last = [], -(2**63)
    for s, tags in read_corner_csv(path):
        if s - last >= gap:
            frames.append((s, tags))
            last = s
    assemble = make_assembler(tag_map, camera)
    return frames, [assemble(s, tags, i) for i, (s, tags) in enumerate(frames)], camera


def _r(v: float, n: int = 6) -> float:
    return round(float(v), n)


TIED_MIN_FRAMES = 20
"""Tags seen in at least this many frames make the position-sigma summary (the acceptance's count)."""


def position_sigma(res: RefineResult, min_frames: int = TIED_MIN_FRAMES) -> dict[str, Any] | None:
    """How well the refined map is tied down: median and largest tag position sigma (mm).

    Over the tags seen in >= ``min_frames`` frames, each tag's sigma the norm over x, y, z.
    Why a summary: most of a well-observed tag's sigma is the map frame's (how far the
    anchors and the nominal prior leave the whole map free to shift and turn), which every
    tag shares, so no flight with the map averages it away. On the laid seed-map flights
    it predicts the error found (x / y RMS over the tags, anchors laid exactly): one anchor
    sheet 0.35 / 0.32 mm predicted, 0.38 / 0.30 mm found; four anchor sheets 0.14 / 0.14 mm
    predicted, 0.14 / 0.13 mm found (configs/maps/README.md). None when no tag was seen
    that often.
    """
    sig = [
        float(np.linalg.norm(t.sigma_position_m)) * 1e3 for t in res.tags.values() if t.frames >= min_frames
    ]
    if not sig:
        return None
    return {
        "tags": len(sig),
        "min_frames": min_frames,
        "median": _r(np.median(sig), 4),
        "max": _r(max(sig), 4),
    }


def _sigma_text(res: RefineResult) -> str:
    """The report's sentence on position_sigma."""
    ps = position_sigma(res)
    if ps is None:
        return f"No tag was seen in {TIED_MIN_FRAMES} frames or more."
    return (
        f"Position sigma of the {ps['tags']} tags seen in >= {ps['min_frames']} frames: median "
        f"{ps['median']:.3f} mm, largest {ps['max']:.3f} mm (mostly the map frame's, shared by all: "
        "more anchors, measured far apart, shrink it)."
    )


def provenance(res: RefineResult, recording: Path) -> dict[str, Any]:
    """The refined map's ``provenance`` block: source, fit, per-tag and per-sheet corrections."""
    tags = {}
    for tid, t in sorted(res.tags.items()):
        tags[tid] = {
            "frames": t.frames,
            "rms_px": _r(t.rms_px, 4),
            "shift_mm": [_r(v * 1e3, 4) for v in t.shift_m],
            "rotation_deg": _r(t.rotation_deg, 5),
            "sheet": t.sheet,
            "moved": t.moved,
            "inconsistent": t.inconsistent,
            # 6x6 covariance of (x, y, z [m], rx, ry, rz [rad], map axes), upper triangle row-major
            "cov": [float(f"{t.cov[i, j]:.4g}") for i in range(6) for j in range(i, 6)],
        }
    sheets = {
        n: {
            "tags": s.tags,
            "observations": s.observations,
            "shift_mm": [_r(v * 1e3, 4) for v in s.shift_m],
            "rotation_deg": _r(s.rotation_deg, 5),
            "scale": _r(s.scale, 7),
            "sigma_position_mm": [_r(v * 1e3, 4) for v in s.sigma_position_m],
        }
        for n, s in res.sheets.items()
    }
    return {
        "tool": "tagvio map refine",
        "source": str(recording),
        "refined_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "frames": res.frames,
        "observations": res.observations,
        "border_left_out": res.border_left_out,
        "corner_rms_px": _r(res.rms_px, 4),
        "sigma_px": _r(res.sigma_px, 4),
        # the detector's outward corner offset estimated with the map (px; None: not estimated)
        "corner_bias_px": None if res.corner_bias_px is None else _r(res.corner_bias_px, 5),
        "corner_bias_sigma_px": None if res.corner_bias_sigma_px is None else _r(res.corner_bias_sigma_px, 5),
        "rounds": res.rounds,
        "position_sigma_mm": position_sigma(res),
        "moved": res.moved,
        "inconsistent": res.inconsistent,
        "tags": tags,
        "sheets": sheets,
    }


def _bias_text(res: RefineResult) -> str:
    """The text ", detector corner bias +0.0071 +- 0.0004 px (outward)" when b was estimated, else empty."""
    if res.corner_bias_px is None or res.corner_bias_sigma_px is None:
        return ""
    way = "outward" if res.corner_bias_px >= 0 else "inward"
    return f", detector corner bias {res.corner_bias_px:+.4f} +- {res.corner_bias_sigma_px:.4f} px ({way})"


def report_md(res: RefineResult, nominal: TagMap, recording: Path) -> str:
    """A Markdown report: the fit, then every tag and sheet sorted by correction."""
    named = {t: "moved" for t in res.moved} | {t: "inconsistent" for t in res.inconsistent}
    rows = sorted(diff_rows(nominal, res.tag_map), key=lambda r: -r["d_mm"])
    obs = {r["id"]: res.tags[r["id"]] for r in rows if r["id"] in res.tags}
    lines = [
        f"# Map refinement of {nominal.source}",
        "",
        f"Recording {recording}: {res.frames} frames ({res.dropped_frames} without a first pose), "
        f"{res.observations} tag observations ({res.border_left_out} left out at the image border), "
        f"{res.unknowns} unknowns; {res.rounds} rounds, {res.seconds:.1f} s; "
        f"corner RMS {res.rms_px:.3f} px, corner noise {res.sigma_px:.3f} px per axis{_bias_text(res)}.",
        f"Moved (prior released): {res.moved or 'none'}; inconsistent (residuals stay large): "
        f"{res.inconsistent or 'none'}.",
        _sigma_text(res),
        "",
        "| tag | sheet | frames | shift x, y, z (mm) | shift (mm) | rotation (deg) | sigma pos (mm) | "
        "sigma rot (deg) | RMS (px) | note |",
        "|---:|---|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        t = obs.get(r["id"])
        if t is None:
            continue
        lines.append(
            f"| {t.id} | {t.sheet or ''} | {t.frames} | {r['dx_mm']:.2f}, {r['dy_mm']:.2f}, {r['dz_mm']:.2f} | "
            f"{r['d_mm']:.3f} | {r['rot_deg']:.4f} | {float(np.linalg.norm(t.sigma_position_m)) * 1e3:.3f} | "
            f"{float(np.linalg.norm(t.sigma_rotation_deg)):.4f} | {t.rms_px:.3f} | {named.get(t.id, '')} |"
        )
    if res.sheets:
        lines += [
            "",
            "| sheet | tags | observations | shift x, y, z (mm) | rotation (deg) | scale - 1 (%) | sigma pos (mm) |",
            "|---|---:|---:|---|---:|---:|---:|",
        ]
        for s in sorted(res.sheets.values(), key=lambda s: -float(np.linalg.norm(s.shift_m))):
            sc = f"{(s.scale - 1) * 100:.3f}"
            sh = ", ".join(f"{v * 1e3:.2f}" for v in s.shift_m)
            sig = float(np.linalg.norm(s.sigma_position_m)) * 1e3
            lines.append(
                f"| {s.name} | {s.tags} | {s.observations} | {sh} | {s.rotation_deg:.4f} | {sc} | {sig:.3f} |"
            )
    return "\n".join(lines) + "\n"


def run(
    recording: Path,
    map_path: Path,
    out: Path,
    camera_path: Path | None,
    opts: RefineOptions,
    say: Any = print,
) -> RefineResult:
    """Refine, write the map, the reports and the picture; return the result."""
    nominal, extra = load_map_doc(map_path)
    prior: MapPrior = prior_from_doc(extra, nominal, str(map_path))
    camera = load_camera(camera_path) if camera_path else None
    say(f"reading {recording}")
    frames, dets, camera = read_recording(recording, nominal, camera, opts.min_interval_s)
    res = refine(nominal, camera, frames, dets, prior, opts, say)
    blocks: dict[str, Any] = {"prior": prior_to_doc(prior), "provenance": provenance(res, recording)}
    if "sheets" in extra:
        blocks["sheets"] = extra["sheets"]
    save_map(res.tag_map, out, blocks)
    stem = out.with_suffix("")
    rep = {k: v for k, v in blocks["provenance"].items()}
    Path(f"{stem}.report.json").write_text(json.dumps(rep, indent=1) + "\n")
    Path(f"{stem}.report.md").write_text(report_md(res, nominal, recording))
    named = {t: "moved" for t in res.moved} | {t: "inconsistent" for t in res.inconsistent}
    plot_diff(
        nominal,
        res.tag_map,
        Path(f"{stem}.png"),
        title=f"refinement of {map_path.name} from {recording.name}: correction per tag",
        sheets=prior.sheets,
        named=named,
    )
    rows = sorted(diff_rows(nominal, res.tag_map), key=lambda r: -r["d_mm"])
    say(format_table(rows[:15], named))
    if len(rows) > 15:
        say(f"... {len(rows) - 15} more in {stem}.report.md")
    say(
        f"moved: {res.moved or 'none'}; inconsistent: {res.inconsistent or 'none'}; corner RMS {res.rms_px:.3f} px"
        f"{_bias_text(res)}; {res.seconds:.1f} s"
    )
    say(_sigma_text(res))
    say(f"wrote {out}, {stem}.report.md, {stem}.report.json, {stem}.png")
    return res
