"""mapgen: the seed tile reproduces the seed maps, and the printed picture detects back exactly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pupil_apriltags
import pytest
from PIL import Image

from tagvio.mapgen import seed_layout
from tagvio.tagmap import load_map

SEEDS = Path(__file__).resolve().parents[1] / "data" / "seed-maps"


@pytest.mark.parametrize(
    ("w", "h", "name"), [(4.9, 3.45, "seed-737"), (3.45, 3.45, "seed-513"), (4.9, 7.1, "seed-1545")]
)
def test_layout_reproduces_seed_maps_id_for_id(w: float, h: float, name: str) -> None:
    gen, seed = seed_layout(w, h), load_map(SEEDS / f"{name}.yaml")
    assert gen.ids() == seed.ids()
    assert max(np.abs(gen.get(i).position - seed.get(i).position).max() for i in seed.ids()) < 1e-9


def test_mapgen_png_detects_every_tag_within_1mm(tmp_path: Path) -> None:
    """Acceptance: mapgen 2.92 x 1.46, detect map.png with pupil-apriltags: all tags, within 1 mm."""
    dpm = 1500.0
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "apps.cli",
            "mapgen",
            "--width",
            "2.92",
            "--height",
            "1.46",
            "--out",
            str(tmp_path),
            "--dpm",
            str(dpm),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "map.pdf").stat().st_size > 1000
    m = load_map(tmp_path / "map.yaml")
    assert len(m) == 169
    img = np.array(Image.open(tmp_path / "map.png"))
    assert img.shape == (round(1.46 * dpm), round(2.92 * dpm))
    det = pupil_apriltags.Detector(families="tagStandard41h12", quad_decimate=1.0, nthreads=2).detect(img)
    found = {d.tag_id: d for d in det}
    assert set(found) == set(m.ids())
    # library pixel coordinates put the image corner at 0: map metres = px / dpm
    err = [np.abs(found[i].center / dpm - m.get(i).position[:2]).max() for i in m.ids()]
    assert max(err) < 1e-3
    for i in m.ids():  # the corners too, in the C library's order
        assert np.abs(found[i].corners / dpm - m.corners_world(i)[:, :2]).max() < 1.5e-3


def test_mapgen_bad_size_is_one_line_error(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "apps.cli",
            "mapgen",
            "--width",
            "0.01",
            "--height",
            "1",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 1 and "no tag fits" in r.stderr
