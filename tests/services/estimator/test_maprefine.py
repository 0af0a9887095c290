"""``tagvio map refine`` on the real TagSLAM recordings (tests/data/tagslam, Apache-2.0).

Steps: import a TagSLAM test (its map keeps TagSLAM's anchor prior: TagSLAM's own gauge),
disturb every other tag by 5 mm / 1 deg in a random direction (seeded) and move one of
them by 5 cm, run ``tagvio map refine`` on the corner CSV, compare the refined map with
TagSLAM's. Result: every tag seen in >= 20 frames within 1 mm and 0.1 deg of TagSLAM's
pose, the moved tag named and no other; the refined map loads with load_map and
multitag on it reproduces TagSLAM's trajectory.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from apps.mapcli import main as map_main
from services.estimator.cli import compare
from services.estimator.cli import main as estimate_main
from tagvio.geometry import rotation_angle
from tagvio.tagmap import Tag, build_map, load_map, load_map_doc, save_map
from tests.conftest import DATA

TS = DATA / "tagslam"


def _disturbed(path, out, anchor, moved, seed=1):
    """The map at ``path`` with every tag but ``anchor`` off by 5 mm / 1 deg, ``moved`` by 5 cm."""
    m, extra = load_map_doc(path)
    rng = np.random.default_rng(seed)
    tags = []
    for t in m:
        T = t.T_WA.copy()
        if t.id != anchor:
            d = rng.normal(size=3)
            d *= (0.05 if t.id == moved else 0.005) / np.linalg.norm(d)
            a = rng.normal(size=3)
            a *= math.radians(1.0) / np.linalg.norm(a)
            T[:3, 3] += d
            T[:3, :3] = Rotation.from_rotvec(a).as_matrix() @ T[:3, :3]
        tags.append(Tag(t.id, t.size, T))
    save_map(build_map(tags, family=m.family), out, extra)


def _refine(imp, nominal, out):
    """``tagvio map refine`` on an imported TagSLAM test's corner CSV."""
    det, cam = str(imp / "detections.csv"), str(imp / "camera.yaml")
    return map_main(["refine", det, "--map", str(nominal), "--camera", cam, "--out", str(out)])


@pytest.mark.parametrize(
    ("test", "anchor", "moved"), [("test_16", 2, 4), ("test_17", 2, 0), ("test_1", 0, 3)]
)
def test_refine_recovers_tagslam_map(tmp_path, test, anchor, moved):
    """Disturbed TagSLAM map -> refined: <= 1 mm, <= 0.1 deg per tag seen in >= 20 frames; moved tag named."""
    imp = tmp_path / "imp"
    assert estimate_main(["import-tagslam", str(TS / test), str(imp)]) == 0
    nominal = tmp_path / "nominal.yaml"
    _disturbed(imp / "map.yaml", nominal, anchor, moved)
    out = tmp_path / "refined.yaml"
    assert _refine(imp, nominal, out) == 0
    truth = load_map(imp / "map.yaml")
    refined = load_map(out)  # the plain loader every service uses
    prov = load_map_doc(out)[1]["provenance"]
    assert prov["moved"] == [moved]
    seen = [t for t in truth.ids() if prov["tags"][t]["frames"] >= 20]
    assert len(seen) == len(truth)
    for tid in seen:
        a, b = truth.tags[tid].T_WA, refined.tags[tid].T_WA
        assert np.linalg.norm(a[:3, 3] - b[:3, 3]) <= 1e-3, tid
        assert math.degrees(rotation_angle(a[:3, :3], b[:3, :3])) <= 0.1, tid
    report = json.loads((tmp_path / "refined.report.json").read_text())
    assert report["moved"] == [moved] and (tmp_path / "refined.png").stat().st_size > 10_000


def test_refined_map_is_a_normal_map(tmp_path):
    """The refined map (provenance block and all) runs through ``tagvio estimate`` like any map.

    multitag on the refined test_17 map matches TagSLAM's trajectory (p95 < 1 mm), as on
    TagSLAM's own map; ``map convert`` keeps the prior and provenance blocks.
    """
    imp = tmp_path / "imp"
    estimate_main(["import-tagslam", str(TS / "test_17"), str(imp)])
    nominal = tmp_path / "nominal.yaml"
    _disturbed(imp / "map.yaml", nominal, anchor=2, moved=-1, seed=3)
    out = tmp_path / "refined.yaml"
    assert _refine(imp, nominal, out) == 0
    doc = yaml.safe_load(out.read_text())
    assert set(doc) == {"tagvio_map", "family", "frame", "tags", "prior", "provenance"}
    assert len(doc["provenance"]["tags"][0]["cov"]) == 21
    # every tag was solved: none is down-weighted against the others (tagvio.tagmap.map_sigmas)
    assert [t.sigma_m for t in load_map(out)] == [0.0] * len(doc["tags"])
    poses = tmp_path / "poses.csv"
    est_args = [
        "--map",
        str(out),
        "--camera",
        str(imp / "camera.yaml"),
        "--detections",
        str(imp / "detections.csv"),
    ]
    assert estimate_main([*est_args, "--estimator", "multitag", "--out", str(poses)]) == 0
    res = compare(poses, imp / "reference.csv")
    assert res["availability"] == 1.0 and res["pos_mm"]["p95"] < 1.0, res
    conv = tmp_path / "conv.yaml"
    assert map_main(["convert", str(out), str(conv)]) == 0
    assert load_map_doc(conv)[1].keys() == {"prior", "provenance"}


def test_map_diff_table_and_picture(tmp_path, capsys):
    """``map diff`` of a map and a copy with one tag shifted 3 mm in x reports exactly that tag."""
    imp = tmp_path / "imp"
    estimate_main(["import-tagslam", str(TS / "test_16"), str(imp)])
    m = load_map(imp / "map.yaml")
    tags = [Tag(t.id, t.size, t.T_WA.copy()) for t in m]
    tags[1].T_WA[0, 3] += 0.003
    b = tmp_path / "b.yaml"
    save_map(build_map(tags, family=m.family), b)
    png = tmp_path / "d.png"
    capsys.readouterr()
    assert map_main(["diff", str(imp / "map.yaml"), str(b), "--png", str(png), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    d = {r["id"]: r["d_mm"] for r in out["tags"]}
    assert d[tags[1].id] == pytest.approx(3.0, abs=1e-5)
    assert all(v < 1e-5 for k, v in d.items() if k != tags[1].id)
    assert out["summary"]["max_mm"] == pytest.approx(3.0, abs=1e-5) and png.stat().st_size > 5_000


def test_refine_bad_input_exits_nonzero(tmp_path, capsys):
    """A CSV without --camera, a missing map and a bad prior block give exit 1 and a message."""
    imp = tmp_path / "imp"
    estimate_main(["import-tagslam", str(TS / "test_17"), str(imp)])
    det = str(imp / "detections.csv")
    assert map_main(["refine", det, "--map", str(imp / "map.yaml"), "--out", str(tmp_path / "r.yaml")]) == 1
    assert "needs --camera" in capsys.readouterr().err
    assert (
        map_main(["refine", det, "--map", str(tmp_path / "no.yaml"), "--out", str(tmp_path / "r.yaml")]) == 1
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text((imp / "map.yaml").read_text().replace("sigma_position_m: 0.0001", "sigma_position_m: -1"))
    cam = ["--camera", str(imp / "camera.yaml")]
    assert map_main(["refine", det, "--map", str(bad), *cam, "--out", str(tmp_path / "r.yaml")]) == 1
    assert "sigma_position_m must be a positive number" in capsys.readouterr().err
    assert not (tmp_path / "r.yaml").exists()


def test_schur_marginals_and_vectorised_cost_match_gtsam(tmp_path):
    """On TagSLAM test_16 (with a sheet): the Schur-complement marginals (tags, sheet, corner bias) equal
    gtsam.Marginals, the cost graph.error.

    Both are independent constructions of the same numbers: GTSAM eliminates the whole
    graph (cameras included) in its own order; ours eliminates the cameras block by block
    and inverts the rest densely. The cost sums the observations vectorised.
    """
    import gtsam
    from gtsam.symbol_shorthand import A, B, S

    from apps.maprefine import read_recording
    from services.estimator import maprefine as mr
    from tagvio.camera_model import load_camera
    from tagvio.mapsheets import Sheet

    imp = tmp_path / "imp"
    estimate_main(["import-tagslam", str(TS / "test_16"), str(imp)])
    nominal = tmp_path / "nominal.yaml"
    _disturbed(imp / "map.yaml", nominal, anchor=2, moved=-1)
    m = load_map(nominal)
    cam = load_camera(imp / "camera.yaml")
    frames, dets, cam = read_recording(imp / "detections.csv", m, cam)
    ids = sorted(m.ids())
    sheet = Sheet(name="s", origin=(0.0, 0.0), size=(1.0, 1.0), tags=tuple(ids[:3]))
    prior = mr.MapPrior(sheets=(sheet,))
    T_CW, est = mr.initial_cameras(m, cam, dets)
    pb = mr.build_problem(m, cam, frames, T_CW, est)
    lay = mr._layout(pb, m, prior, biased=True)
    proj = mr.Projector(cam.K)
    opts = mr.RefineOptions()
    graph, cost = mr._graph(pb, lay, prior, proj, 0.3, opts, np.zeros(len(pb.tag_ids), bool))
    values = mr._initial_values(pb, lay)
    assert cost(values) == pytest.approx(graph.error(values), rel=1e-12)
    values, _, _ = mr._solve((graph, cost), values, opts, 3, len(pb.tag_ids))
    assert cost(values) == pytest.approx(graph.error(values), rel=1e-12)
    C_tags, C_sheets, var_b = mr._marginals(graph, values, len(pb.tag_ids), len(lay.sheets), lay.biased)
    marg = gtsam.Marginals(graph, values)
    for i in range(len(pb.tag_ids)):
        ref = marg.marginalCovariance(A(i))
        assert np.abs(C_tags[i] - ref).max() <= 1e-6 * np.abs(ref).max()
    ref = marg.marginalCovariance(S(0))
    assert np.abs(C_sheets[0] - ref).max() <= 1e-6 * np.abs(ref).max()
    assert lay.biased and var_b == pytest.approx(marg.marginalCovariance(B(0))[0, 0], rel=1e-6)
