"""Tag maps: the seed maps import exactly; bad maps are refused with the file and entry named."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pupil_apriltags
import pytest
import yaml

from tagvio.errors import MapError
from tagvio.raster import draw_tag
from tagvio.tagmap import load_map, map_info, save_map, seed_size_for_id, tag_corners_local

SEEDS = Path(__file__).resolve().parents[1] / "data" / "seed-maps"


@pytest.mark.parametrize(
    ("name", "count", "by_size"),
    [
        ("seed-737", 737, {"0.256": 18, "0.128": 99, "0.064": 252, "0.032": 368}),
        ("seed-1545", 1545, {"0.256": 35, "0.128": 212, "0.064": 526, "0.032": 772}),
        ("seed-513", 513, {"0.256": 13, "0.128": 68, "0.064": 176, "0.032": 256}),
    ],
)
def test_seed_maps_import_exactly(name: str, count: int, by_size: dict[str, int]) -> None:
    m = load_map(SEEDS / f"{name}.yaml")
    assert len(m) == count
    assert m.counts_by_size() == by_size
    assert m.family == "tagStandard41h12" and m.frame == "local_frd"
    for t in m:
        assert t.size == seed_size_for_id(t.id)
        assert t.position[2] == 0.0 and np.allclose(t.T_WA[:3, :3], np.eye(3))
    lo, _ = m.extent()
    assert lo[0] == pytest.approx(0.073) and lo[1] == pytest.approx(0.073)


def test_seed_lookup_is_index_from_class_base() -> None:
    """ORIGINAL-CODE 3.1: id 100 is the first L location, id 1000 the first S location."""
    m = load_map(SEEDS / "seed-737.yaml")
    assert np.allclose(m.get(100).position[:2], [0.621, 0.256])
    assert np.allclose(m.get(1000).position[:2], [0.53, 0.0735])
    assert np.allclose(m.get(1188).position[:2], [0.803, 0.1645])  # the seed note's example
    assert m.get(999) is None and 999 not in m


@pytest.mark.parametrize(
    ("tid", "size"),
    [(0, 0.256), (99, 0.256), (100, 0.128), (399, 0.128), (400, 0.064), (1000, 0.032), (5000, 0.032)],
)
def test_size_classes_by_id(tid: int, size: float) -> None:
    assert seed_size_for_id(tid) == size


def test_corner_order_is_the_c_library_order() -> None:
    """Draw a tag, detect it with the C library: det->p matches tag_corners_local's order.

    Independent construction: the pixel of each local corner under a known homography must
    be the corner the library reports at the same index (library coordinates are +0.5 px).
    """
    canvas = np.ones((300, 300), np.float32)
    s = 80.0
    H = np.array(
        [
            [s * math.cos(0.3), -s * math.sin(0.3), 150.0],
            [s * math.sin(0.3), s * math.cos(0.3), 140.0],
            [0, 0, 1],
        ]
    )
    draw_tag(canvas, "tagStandard41h12", 5, H)
    det = pupil_apriltags.Detector(families="tagStandard41h12").detect((canvas * 255).astype(np.uint8))
    assert [d.tag_id for d in det] == [5]
    local = tag_corners_local(1.0)
    expected = (np.c_[local[:, :2], np.ones(4)] @ H.T)[:, :2]
    assert np.abs(det[0].corners - 0.5 - expected).max() < 0.3


def test_corners_world_follow_pose() -> None:
    m = load_map(SEEDS / "seed-737.yaml")
    c = m.corners_world(0)
    assert np.allclose(c.mean(axis=0), m.get(0).position)
    assert np.allclose(c[0], m.get(0).position + [-0.128, 0.128, 0])  # bottom-left: -x, +y (y down)


def write(tmp: Path, doc: object) -> Path:
    p = tmp / "m.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def native(tags: list[dict]) -> dict:
    return {"tagvio_map": 1, "family": "tagStandard41h12", "frame": "local_frd", "tags": tags}


def test_native_round_trip_with_rotated_tags(tmp_path: Path) -> None:
    q = [math.cos(0.2), 0.0, math.sin(0.2), 0.0]
    p = write(tmp_path, native([{"id": 3, "size": 0.1, "position": [1, 2, -0.5], "rotation": q}]))
    m = load_map(p)
    save_map(m, tmp_path / "out.yaml")
    m2 = load_map(tmp_path / "out.yaml")
    assert np.allclose(m.get(3).T_WA, m2.get(3).T_WA, atol=1e-9)


@pytest.mark.parametrize(
    ("tags", "match"),
    [
        (
            [{"id": 1, "size": 0.1, "position": [0, 0, 0]}, {"id": 1, "size": 0.1, "position": [1, 0, 0]}],
            "duplicate tag id 1",
        ),
        ([{"id": 2, "size": 0.1, "position": [0, float("nan"), 0]}], r"tags\[0\] \(id 2\).*non-finite"),
        (
            [{"id": 2, "size": -0.1, "position": [0, 0, 0]}],
            r"tags\[0\] \(id 2\): size must be a positive number",
        ),
        ([{"id": 2, "size": 0.0, "position": [0, 0, 0]}], "size must be a positive number"),
        ([{"id": -4, "size": 0.1, "position": [0, 0, 0]}], "id must be a non-negative integer"),
        ([{"id": 2, "size": 0.1, "position": [0, 0]}], "position must be a list of 3"),
        ([{"id": 2, "size": 0.1, "position": [0, 0, 0], "rotation": [0, 0, 0, 0]}], "not a valid quaternion"),
    ],
)
def test_bad_native_maps_name_file_and_entry(tmp_path: Path, tags: list[dict], match: str) -> None:
    p = write(tmp_path, native(tags))
    with pytest.raises(MapError, match=match) as err:
        load_map(p)
    assert str(p) in str(err.value)


def test_unknown_family_and_frame(tmp_path: Path) -> None:
    doc = native([{"id": 0, "size": 0.1, "position": [0, 0, 0]}])
    with pytest.raises(MapError, match="unknown tag family 'tag99h1'"):
        load_map(write(tmp_path, {**doc, "family": "tag99h1"}))
    with pytest.raises(MapError, match="unknown frame 'enu'"):
        load_map(write(tmp_path, {**doc, "frame": "enu"}))


def test_seed_map_whose_ids_and_locations_disagree(tmp_path: Path) -> None:
    doc = {
        "node": {
            "ros__parameters": {
                "tag_ids": [0, 1, 100],
                "tags_locations_XL": [0.2, 0.2],
                "tags_locations_L": [1, 1],
            }
        }
    }
    with pytest.raises(
        MapError, match=r"disagree: located but not listed \[\], listed but without a location \[1\]"
    ):
        load_map(write(tmp_path, doc))
    doc["node"]["ros__parameters"]["tags_locations_XL"] = [0.2, float("nan")]
    doc["node"]["ros__parameters"]["tag_ids"] = [0, 100]
    with pytest.raises(MapError, match="tag id 0: .*non-finite"):
        load_map(write(tmp_path, doc))


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="cannot read map file"):
        load_map(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("tags: [unclosed")
    with pytest.raises(MapError, match="not valid YAML"):
        load_map(tmp_path / "bad.yaml")
    (tmp_path / "other.yaml").write_text("hello: 1\n")
    with pytest.raises(MapError, match="neither a tagvio map"):
        load_map(tmp_path / "other.yaml")


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apps.cli", *args], capture_output=True, text=True, check=False
    )


def test_cli_map_info_json_and_convert(tmp_path: Path) -> None:
    r = run_cli("map", "info", str(SEEDS / "seed-513.yaml"), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info == map_info(load_map(SEEDS / "seed-513.yaml"))
    assert set(info) == {"family", "frame", "count", "by_size", "extent"}
    r = run_cli("map", "convert", str(SEEDS / "seed-513.yaml"), str(tmp_path / "n.yaml"))
    assert r.returncode == 0, r.stderr
    a, b = load_map(SEEDS / "seed-513.yaml"), load_map(tmp_path / "n.yaml")
    assert a.ids() == b.ids() and all(np.allclose(a.get(i).T_WA, b.get(i).T_WA) for i in a.ids())


def test_cli_refuses_duplicate_with_one_line(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        native(
            [{"id": 7, "size": 0.1, "position": [0, 0, 0]}, {"id": 7, "size": 0.1, "position": [1, 0, 0]}]
        ),
    )
    r = run_cli("map", "info", str(p))
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "duplicate tag id 7" in r.stderr
