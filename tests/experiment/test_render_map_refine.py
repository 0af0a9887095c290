"""A flight over a misprinted map: render from the laid map, estimate with the nominal one, refine.

Steps: the seed 737-tag layout tiled on A3 sheets (mapgen's tiling), one sheet beside the
square's start measured (an anchor with 0.2 mm / 0.02 deg sigmas, as ``tagvio mapgen
--anchor-sheet`` writes it); the map as laid: every other sheet shifted 2-10 mm and rotated
up to 0.5 deg, one sheet under the flight printed 0.5 % too large, the anchor within its
sigmas (tagvio map misprint); a 13 s lockstep flight (a 0.4 m square at 0.8 m) whose camera
renders the laid map (scenario ``map``) while detector and estimator use the nominal one
(``estimator_map``); ``tagvio map refine`` on its recording. Result over the tags seen in
>= 20 frames: the shape of the refined map (after the rigid best fit that images cannot
fix) matches the laid map within 0.6 mm RMS and 10x better than the nominal one (measured
0.239 mm against 6.07 mm, 2026-12-17 branch refine4; 1.01 mm before cut tags took their
page's print scale, ties were 0.1 mm and heights had a floor prior; the 75 s flight of
configs/maps/README.md gives 0.28 mm), and, held by the anchor, the map frame too: within
1.2 mm RMS without any fit (measured 0.796 mm, before 1.78 mm; the 75 s flight: 0.60 mm).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from apps import experiment
from apps.mapcli import main as map_main
from apps.mapdiff import diff_rows, gauge
from tagvio.mapgen import seed_layout, sheets_for
from tagvio.mapsheets import page_size
from tagvio.tagmap import load_map, load_map_doc, save_map

REPO = Path(__file__).resolve().parents[2]
SQUARE = {
    "test": 0,
    "MotionStart": 3.0,
    "Tmotion": 1.5,
    "Trest": 0.5,
    "StartingPoint": [2.65, 1.925, -0.8],
    "deltaX": 0.4,
    "deltaY": 0.4,
    "square_order": "humble",
}


def _rms_mm(a, b, ids, T=None):
    rows = {r["id"]: r["d_mm"] for r in diff_rows(a, b, T)}
    return float(np.sqrt(np.mean([rows[t] ** 2 for t in ids])))


@pytest.mark.slow
def test_refine_from_a_flight_over_a_laid_map(tmp_path: Path) -> None:
    """Nominal vs laid map several mm apart; refined vs laid within 1 mm RMS (shape) after one flight."""
    m = seed_layout(4.9, 3.45)
    sheets = sheets_for(m, 4.9, 3.45, page_size("A3"), 0.01)
    nominal = tmp_path / "nominal.yaml"
    prior = {
        "sigma_position_m": 0.005,
        "sigma_rotation_deg": 1.0,
        "sigma_tilt_deg": 0.02,
        "sigma_height_m": 0.0005,
    }  # as mapgen --sheet

    def at(x: float, y: float) -> str:
        return next(s.name for s in sheets if s.tags and s.origin[0] <= x < s.origin[0] + s.size[0]
                    and s.origin[1] <= y < s.origin[1] + s.size[1])  # fmt: skip

    # the sheet under the square's first corner is the one printed too large; the one beside it
    # (-x, under the square's first leg) is measured: the anchor, as tagvio mapgen --anchor-sheet writes it
    under, anchor = at(2.65, 1.925), at(2.3, 1.7)
    assert anchor != under
    prior["sheets"] = {anchor: {"sigma_position_m": 0.0002, "sigma_rotation_deg": 0.02}}
    save_map(m, nominal, {"prior": prior, "sheets": [s.to_doc() for s in sheets]})
    laid = tmp_path / "laid.yaml"
    assert map_main(["misprint", str(nominal), str(laid), "--seed", "3", "--scaled-sheet", under]) == 0
    applied = json.loads(laid.with_suffix(".sheets.json").read_text())
    assert applied[under]["scale"] == 1.005

    doc = yaml.safe_load((REPO / "configs" / "scenarios" / "qr01-hover.yaml").read_text())
    doc.update(
        name="laid", map=str(laid), estimator_map=str(nominal), trajectory=SQUARE, estimator="multitag"
    )
    doc["launch"] = [2.65, 1.875]
    scn = tmp_path / "laid-scn.yaml"
    scn.write_text(yaml.safe_dump(doc))
    out = tmp_path / "flight"
    assert experiment.main([str(scn), "--out", str(out), "--seed", "3"]) == 0

    refined = tmp_path / "refined.yaml"
    assert (
        map_main(["refine", str(out / "recording.mcap"), "--map", str(nominal), "--out", str(refined)]) == 0
    )
    prov = load_map_doc(refined)[1]["provenance"]
    seen = [t for t, v in prov["tags"].items() if v["frames"] >= 20]
    assert len(seen) >= 30
    truth, nom, ref = load_map(laid), load_map(nominal), load_map(refined)
    before = _rms_mm(truth, nom, seen, gauge(truth, nom, seen))
    after = _rms_mm(truth, ref, seen, gauge(truth, ref, seen))
    assert before > 3.0, before
    assert after <= 0.6 and after < before / 10, (after, before)  # 13 s; the 75 s flight: 0.28 mm
    framed = _rms_mm(truth, ref, seen)  # in the map frame, without the best fit: the anchor fixes it
    assert framed <= 1.2 and framed < _rms_mm(truth, nom, seen) / 3, framed  # measured 0.796 mm
    assert prov["sheets"][anchor]["sigma_position_mm"][0] < 0.3
    assert prov["moved"] == []
    # a tag the refinement never saw on a seen sheet moved with its sheet
    sheet_of = {t: s["name"] for s in load_map_doc(refined)[1]["sheets"] for t in s["tags"]}
    unseen = [t for t in nom.ids() if t not in prov["tags"] and sheet_of.get(t) in prov["sheets"]]
    assert unseen
    for t in unseen:
        assert np.linalg.norm(ref.tags[t].position - nom.tags[t].position) > 1e-4
