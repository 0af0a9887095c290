"""Simulated flights where the world is not the map about one tag (issue 18, item 1, lockstep).

The short hover of qr01-hover with multitag. Tag 149 is the large tag beside the launch
point, in view all through the hover. Two kinds of wrong:

- moved: the detector and the estimator are given the seed map with tag 149 moved by 5, 10
  or 25 m (``estimator_map``); the world is rendered from the true map;
- duplicate: a second print of 149 lies on the mat 1 mm up, over tag 148, 0.365 m from the
  real 149 (``extra_tags``: drawn by the renderer, in no map the pipeline gets); both prints
  are in view together at the hover.

The reference is the clean flight (same scenario, nothing wrong), flown once. Result: each
wrong flight flies (exit 0), every vision pose within 5 cm of the simulator's truth and of
the clean flight's pose of the same stamp, the flown trajectory within 5 cm of the clean
one, poses on >= 95 % of the frames, and ``tagvio map check`` on the recording names tag
149 (moved by the offset / duplicate, seen twice in one frame).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from apps import experiment
from apps.mapcli import main as map_main
from services.recorder.mcapio import load_messages
from tagvio.tagmap import Tag, build_map, load_map, save_map

REPO = Path(__file__).resolve().parents[2]
SEED = REPO / "configs/maps/seed-737.yaml"
SHORT = {"test": 2, "MotionStart": 3.0, "Tmotion": 1.0, "Trest": 1.5, "StartingPoint": [2.45, 1.725, -0.8]}
TAG = 149
OVER_148 = [2.081, 1.716, -0.001]  # tag 148's centre, 1 mm above the mat


def _fly(tmp: Path, name: str, **extra: Any) -> tuple[dict[str, Any], Path]:
    """Fly the short hover with ``extra`` scenario keys; (metrics, recording)."""
    scn = yaml.safe_load((REPO / "configs/scenarios/qr01-hover.yaml").read_text())
    scn.update(name=name, trajectory=SHORT, estimator="multitag", **extra)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(scn))
    out = tmp / name
    assert experiment.main([str(path), "--out", str(out)]) == 0
    return json.loads((out / "metrics.json").read_text()), out / "recording.mcap"


def _series(recording: Path) -> dict[str, dict[int, np.ndarray]]:
    """{"vo": stamp -> p of each valid VisionPose, "truth": stamp -> p of the simulator's truth}."""
    out: dict[str, dict[int, np.ndarray]] = {"vo": {}, "truth": {}}
    for key, rows in load_messages(recording).items():
        kind = "vo" if key.endswith("/vo/main") else "truth" if key.endswith("/sim/truth") else None
        if kind:
            out[kind] = {m["stamp_ns"]: np.asarray(m["p"]) for _, m in rows if m.get("valid", True)}
    return out


def _max_apart(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
    common = sorted(set(a) & set(b))
    assert len(common) >= 0.95 * len(a), (len(common), len(a))
    return max(float(np.linalg.norm(a[s] - b[s])) for s in common)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[int, np.ndarray]]:
    """The clean flight's vision poses and truth."""
    m, rec = _fly(tmp_path_factory.mktemp("clean"), "clean")
    assert m["vo"]["max_m"] <= 0.01, m
    return _series(rec)


def _assert_like_clean(m: dict[str, Any], rec: Path, clean: dict[str, dict[int, np.ndarray]]) -> None:
    assert m["vo"]["max_m"] <= 0.05 and m["availability"] >= 0.95, m
    s = _series(rec)
    assert _max_apart(clean["vo"], s["vo"]) <= 0.05
    assert _max_apart(clean["truth"], s["truth"]) <= 0.05


def _check(rec: Path, tag_map: Path, capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    assert map_main(["check", str(rec), "--map", str(tag_map)]) == 3
    return capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("offset_m", [5.0, 10.0, 25.0])
def test_a_flight_with_a_moved_tag_in_the_map(tmp_path: Path, capsys, clean, offset_m) -> None:
    """Steps: fly the short hover with tag 149 moved in the pipeline's map; map check its recording."""
    tags = []
    for t in load_map(SEED):
        T = np.array(t.T_WA, dtype=np.float64)
        if t.id == TAG:
            T[0, 3] += offset_m
        tags.append(Tag(t.id, t.size, T))
    wrong = tmp_path / "wrong.yaml"
    save_map(build_map(tags), wrong)
    m, rec = _fly(tmp_path, "moved", estimator_map=str(wrong))
    _assert_like_clean(m, rec, clean)
    report = _check(rec, wrong, capsys)
    assert f"tag {TAG} moved: seen {offset_m:.2f} m from its map position" in report, report
    assert report.count(" moved: ") == 1, report


@pytest.mark.slow
def test_a_flight_over_a_second_print_of_a_tag(tmp_path: Path, capsys, clean) -> None:
    """Steps: fly the short hover with a second print of 149 on the mat; map check its recording."""
    m, rec = _fly(tmp_path, "duplicate", extra_tags=[{"id": TAG, "position": OVER_148}])
    dets = load_messages(rec, lambda k: k.endswith("/detections"))
    twice = sum([t["id"] for t in msg["tags"]].count(TAG) > 1 for rows in dets.values() for _, msg in rows)
    assert twice >= 20, twice  # the renderer drew it and the detector saw both prints
    _assert_like_clean(m, rec, clean)
    report = _check(rec, SEED, capsys)
    assert f"tag {TAG} duplicate: fits its map position in" in report, report
    assert "seen twice in one frame" in report and "0.36 m away" in report, report
