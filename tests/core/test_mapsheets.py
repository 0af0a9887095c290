"""Printed sheets: tiling, the pages mapgen writes, the sheets block, a simulated misprint."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from tagvio import mapgen
from tagvio.errors import MapError, TagvioError
from tagvio.mapsheets import best_offset, misprint, page_size, sheets_from_doc, tile
from tagvio.tagmap import load_map_doc


def test_tile_puts_whole_tags_on_sheets_and_cut_ones_on_none():
    """Two cells of 1 x 1 m: a tag inside the first, one inside the second, one across the line."""
    centres = {1: (0.5, 0.5, 0.1), 2: (1.5, 0.5, 0.1), 3: (1.0, 0.5, 0.1)}
    sheets = tile(centres, 2.0, 1.0, (1.0, 1.0))
    assert [(s.name, s.tags) for s in sheets] == [("r1c1", (1,)), ("r1c2", (2,))]
    shifted = tile(centres, 2.0, 1.0, (1.0, 1.0), best_offset(centres, (1.0, 1.0)))
    assert sum(len(s.tags) for s in shifted) == 3  # a grid shift exists that cuts none


def test_page_sizes_and_errors():
    assert page_size("a4") == (0.210, 0.297) and page_size("0.3x0.45") == (0.3, 0.45)
    with pytest.raises(MapError, match="expected A4, A3 or WxH"):
        page_size("letter")


def test_mapgen_sheet_writes_pages_and_the_sheets_block(tmp_path):
    """mapgen --sheet A4 on a 1.46 m tile: one PDF page per sheet, each sheet's tags wholly on it."""
    assert mapgen.main(["--width", "1.46", "--height", "1.46", "--out", str(tmp_path), "--sheet", "A4"]) == 0
    m, extra = load_map_doc(tmp_path / "map.yaml")
    sheets = sheets_from_doc(extra["sheets"], "map", m.ids())
    assert extra["prior"]["sigma_tilt_deg"] == 0.02 and extra["prior"]["sigma_height_m"] == 0.0005
    pdf = (tmp_path / "map-pages.pdf").read_bytes()
    assert (
        pdf.count(b"/Type /Page\n") + pdf.count(b"/Type /Page ") + pdf.count(b"/Type /Page/")
        >= len(sheets)
        > 10
    )
    for s in sheets:
        for t in s.tags:
            x, y = m.tags[t].position[:2]
            half = 0.9 * m.tags[t].size  # printed width = 9/5 of the tag size
            assert s.origin[0] - 1e-9 <= x - half and x + half <= s.origin[0] + s.size[0] + 1e-9
            assert s.origin[1] - 1e-9 <= y - half and y + half <= s.origin[1] + s.size[1] + 1e-9
    on = {t for s in sheets for t in s.tags}
    assert 0 < len(on) < len(m)


def test_sheets_block_errors(tmp_path):
    with pytest.raises(MapError, match="tag 5 is not in the map"):
        sheets_from_doc([{"name": "a", "tags": [5]}], "m", [1, 2])
    with pytest.raises(MapError, match="already on sheet a"):
        sheets_from_doc([{"name": "a", "tags": [1]}, {"name": "b", "tags": [1]}], "m", [1, 2])


def test_misprint_moves_each_sheet_rigidly_and_scales_one(tmp_path):
    """Distances between tags of one sheet are kept (x 1.005 on the scaled one, sizes too);
    every sheet moves 2-10 mm."""
    mapgen.main(["--width", "1.46", "--height", "1.46", "--out", str(tmp_path), "--sheet", "A4"])
    m, extra = load_map_doc(tmp_path / "map.yaml")
    sheets = [s for s in sheets_from_doc(extra["sheets"], "map", m.ids()) if len(s.tags) >= 2]
    laid, applied = misprint(m, sheets, np.random.default_rng(4), scaled=sheets[0].name)
    for s in sheets:
        k = 1.005 if s is sheets[0] else 1.0
        assert applied[s.name]["scale"] == k
        assert 0.002 <= math.hypot(applied[s.name]["dx_m"], applied[s.name]["dy_m"]) <= 0.010
        for a, b in itertools.combinations(s.tags, 2):
            d0 = np.linalg.norm(m.tags[a].position - m.tags[b].position)
            d1 = np.linalg.norm(laid.tags[a].position - laid.tags[b].position)
            assert d1 == pytest.approx(k * d0, abs=1e-9)
        assert laid.tags[s.tags[0]].size == pytest.approx(k * m.tags[s.tags[0]].size)


def test_mapgen_anchor_sheet_and_misprint_lays_it_at_its_measured_place(tmp_path, capsys):
    """mapgen --anchor-sheet writes the sheet's measurement sigmas into the prior block; misprint lays
    that sheet within them (4 sigma) while every other sheet gets the errors it gets without the anchor."""
    from apps.mapcli import main as map_main

    argv = ["--width", "1.46", "--height", "1.46", "--sheet", "A4"]
    with pytest.raises(TagvioError, match="--anchor-sheet r9c9: no sheet"):
        mapgen.main([*argv, "--out", str(tmp_path / "x"), "--anchor-sheet", "r9c9"])
    assert mapgen.main([*argv, "--out", str(tmp_path / "plain")]) == 0
    m, extra = load_map_doc(tmp_path / "plain" / "map.yaml")
    name = next(s.name for s in sheets_from_doc(extra["sheets"], "map", m.ids()) if len(s.tags) >= 2)
    assert mapgen.main([*argv, "--out", str(tmp_path / "anch"), "--anchor-sheet", name]) == 0
    from services.estimator.maprefine import prior_from_doc

    am, extra = load_map_doc(tmp_path / "anch" / "map.yaml")
    assert extra["prior"]["sheets"] == {
        name: {
            "sigma_position_m": 0.0002,
            "sigma_rotation_deg": 0.02,
            "sigma_tilt_deg": 0.02,
            "sigma_height_m": 0.0002,
        }
    }
    prior = prior_from_doc(extra, am)
    assert prior.of_sheet(name).position_m == 0.0002 and prior.of_sheet("r1c1") == prior.default
    assert prior.default.height == 0.0005 and prior.of_sheet(name).height == 0.0002
    extra["prior"]["sigma_height_m"] = 0.0
    with pytest.raises(MapError, match="sigma_height_m must be a positive number"):
        prior_from_doc(extra, am)
    extra["prior"]["sigma_height_m"] = 0.0005
    extra["prior"]["sheets"] = {"r9c9": {"sigma_position_m": 0.0002}}
    with pytest.raises(MapError, match="sheets: 'r9c9' is not a sheet of the map"):
        prior_from_doc(extra, am)
    for d in ("plain", "anch"):
        assert map_main(["misprint", str(tmp_path / d / "map.yaml"), str(tmp_path / f"{d}.yaml")]) == 0
    assert f"{name} anchored" in capsys.readouterr().out
    plain, anch = (json.loads((tmp_path / f"{d}.sheets.json").read_text()) for d in ("plain", "anch"))
    assert math.hypot(plain[name]["dx_m"], plain[name]["dy_m"]) >= 0.002
    assert max(abs(anch[name]["dx_m"]), abs(anch[name]["dy_m"])) <= 4 * 0.0002
    assert 0 < abs(anch[name]["rot_deg"]) <= 4 * 0.02
    assert {k: v for k, v in anch.items() if k != name} == {k: v for k, v in plain.items() if k != name}
