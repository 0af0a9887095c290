"""A simulated flight whose map is wrong about one tag (issue 18, item 1, lockstep).

The world is rendered from the seed map; the detector and the estimator (multitag) are given
the same map with tag 149 moved by 5, 10 or 25 m (``estimator_map``). Tag 149 is the large
tag 4 cm from the launch point: under the camera on the ground, at take-off and in the
hover. Result: the flight flies (exit 0), every vision pose within 5 cm of the simulator's
truth, poses on >= 95 % of the frames, and ``tagvio map check`` on the recording names
tag 149 as moved by the offset.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from apps import experiment
from apps.mapcli import main as map_main
from tagvio.tagmap import Tag, build_map, load_map, save_map

REPO = Path(__file__).resolve().parents[2]
SHORT = {"test": 2, "MotionStart": 3.0, "Tmotion": 1.0, "Trest": 1.5, "StartingPoint": [2.45, 1.725, -0.8]}
TAG = 149


@pytest.mark.slow
@pytest.mark.parametrize("offset_m", [5.0, 10.0, 25.0])
def test_a_flight_with_a_moved_tag_in_the_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], offset_m
) -> None:
    """Steps: fly the short hover with the wrong map; map check its recording against that map."""
    tags = []
    for t in load_map(REPO / "configs/maps/seed-737.yaml"):
        T = np.array(t.T_WA, dtype=np.float64)
        if t.id == TAG:
            T[0, 3] += offset_m
        tags.append(Tag(t.id, t.size, T))
    wrong = tmp_path / "wrong.yaml"
    save_map(build_map(tags), wrong)
    scn = yaml.safe_load((REPO / "configs/scenarios/qr01-hover.yaml").read_text())
    scn.update(name="wrong-map", trajectory=SHORT, estimator="multitag", estimator_map=str(wrong))
    path = tmp_path / "scn.yaml"
    path.write_text(yaml.safe_dump(scn))
    out = tmp_path / "out"
    assert experiment.main([str(path), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vo"]["max_m"] <= 0.05 and m["availability"] >= 0.95, m
    capsys.readouterr()
    assert map_main(["check", str(out / "recording.mcap"), "--map", str(wrong)]) == 3
    report = capsys.readouterr().out
    assert f"tag {TAG} moved: seen {offset_m:.2f} m from its map position" in report, report
    assert report.count(" moved: ") == 1, report
