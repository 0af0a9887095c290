"""The viz core: an .rrd of a synthetic flight, checked by the rerun CLI; geometry helpers.

The flight comes from services.viz.synthetic: a circle over the seed-737 map with truth,
setpoint, rendered frames, detections (corners projected from truth), VisionPose with one
rejected candidate per frame, and EKF odometry.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.viz.config import Config
from services.viz.core import ellipsoid_axes, tag_quads, write_rrd, xyzw
from services.viz.synthetic import synthetic_flight
from tagvio import keys
from tagvio.camera_model import CameraModel
from tagvio.geometry import rot_to_quat, transform
from tagvio.tagfamily import family_info, tag_bitmap
from tagvio.tagmap import Tag, build_map, load_map
from tagvio.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[3]
RERUN = Path(sys.executable).parent / "rerun"
MAP = REPO / "configs" / "maps" / "seed-737.yaml"

EXPECTED = {
    "/world",
    "/world/map/axes",
    "/world/map/tags",
    "/world/map/seen",
    "/world/body",
    "/world/body/frame",
    "/world/body/camera",
    "/world/body/camera/image",
    "/world/body/camera/image/tags",
    "/world/vo/main/candidates",
    "/world/vo/main/pose",
    "/world/ekf",
    "/world/truth",
    "/world/setpoint",
    "/world/trajectories/vo/main",
    "/world/trajectories/ekf",
    "/world/trajectories/truth",
    "/world/trajectories/setpoint",
    "/plots/position/x/vo_main",
    "/plots/position/z/truth",
    "/plots/position/y/ekf",
    "/plots/position/x/setpoint",
    "/plots/error/vo_main",
    "/plots/error/ekf",
    "/plots/timing/compute_ms/main",
    "/plots/timing/latency_ms/main",
    "/plots/timing/detector_ms",
}


def _entities(rrd: Path) -> dict[str, str]:
    """Entity path -> the columns line of every chunk ``rerun rrd print`` lists."""
    out = subprocess.run([RERUN, "rrd", "print", rrd], capture_output=True, text=True, check=True).stdout
    found: dict[str, str] = {}
    for m in re.finditer(r" - (/\S+) - data columns: \[(.*)\]", out):
        found[m.group(1)] = found.get(m.group(1), "") + " " + m.group(2)
    return found


@pytest.mark.parametrize("textures", [True, False])
def test_flight_rrd_verifies_and_holds_the_view(tmp_path: Path, textures: bool) -> None:
    """Steps: write a 2 s synthetic flight with write_rrd; `rerun rrd verify`; list entities.

    Result: the file verifies, every entity of the view is present (tags as a textured Mesh3D
    or as Boxes3D), the camera carries a Pinhole, and the rejected candidate's reason is in
    the data as its label.
    """
    tag_map = load_map(MAP)
    cam = CameraModel.simple(720, 480, 600.0, name=keys.DEFAULT_CAMERA)
    veh = load_vehicle("qr01")
    msgs = list(synthetic_flight(tag_map, cam, veh.T_BC, duration_s=2.0, frames_every=4))
    out = tmp_path / "flight.rrd"
    counts = write_rrd(out, tag_map, None, None, msgs, config=Config(textures=textures))
    assert counts["vision_pose"] == 40 and counts["frames_logged"] == 10 and counts["truth"] == 100

    subprocess.run([RERUN, "rrd", "verify", out], check=True, capture_output=True)
    ents = _entities(out)
    missing = EXPECTED - set(ents)
    assert not missing, f"missing entities: {sorted(missing)}"
    assert ("Mesh3D:albedo_texture_buffer" in ents["/world/map/tags"]) == textures
    assert ("Boxes3D:labels" in ents["/world/map/tags"]) != textures
    assert "Pinhole:image_from_camera" in ents["/world/body/camera"]
    assert "Transform3D:translation" in ents["/world/body/camera"]
    assert "Ellipsoids3D:half_sizes" in ents["/world/vo/main/pose"]

    dump = subprocess.run(
        [RERUN, "rrd", "print", "-vvv", out], capture_output=True, text=True, check=True
    ).stdout
    assert "iqr: outside fence" in dump


def test_wxyz_to_xyzw_matches_scipy() -> None:
    """Steps: random rotations R; tagvio quaternion rot_to_quat(R) -> xyzw(); scipy's as_quat.

    Result: the same rotation (scipy's quaternions are [x, y, z, w]), up to sign.
    """
    rng = np.random.default_rng(3)
    for rv in rng.normal(size=(20, 3)):
        R = Rotation.from_rotvec(rv)
        got = np.asarray(xyzw(rot_to_quat(R.as_matrix())).xyzw, dtype=np.float64)
        want = R.as_quat()
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-6


def test_ellipsoid_axes_rebuild_the_covariance() -> None:
    """Steps: C = R diag(s^2) R^T for a random R; ellipsoid_axes(C, 3).

    Result: half-axes are 3 s (as a set) and R_e diag((a/3)^2) R_e^T gives C back.
    """
    rng = np.random.default_rng(5)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    s = np.array([0.01, 0.02, 0.05])
    cov = np.zeros((6, 6))
    cov[:3, :3] = R @ np.diag(s**2) @ R.T
    cov[3:, 3:] = np.eye(3) * 1e-4
    half, q = ellipsoid_axes(cov.reshape(-1), 3.0)
    assert np.allclose(np.sort(half), 3.0 * s)
    Re = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    assert np.allclose(Re @ np.diag((half / 3.0) ** 2) @ Re.T, cov[:3, :3], atol=1e-12)


def test_tag_texture_is_laid_out_like_the_printed_tag() -> None:
    """Steps: a 2-tag map (one rotated by 90 deg about z); sample the atlas at random points
    of each quad by bilinear uv interpolation; look up the same points in tag_bitmap.

    Result: the texel under every world point equals the bitmap cell of that point in the
    tag frame (x right = columns, y down = rows), so the quads show the tags unmirrored,
    with the black border on the tag's size.
    """
    rot = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    tags = [
        Tag(id=3, size=0.2, T_WA=transform(np.eye(3), [1.0, 2.0, 0.0])),
        Tag(id=451, size=0.1, T_WA=transform(rot, [0.5, 0.4, 0.0])),
    ]
    tag_map = build_map(tags)
    info = family_info(tag_map.family)
    verts, tris, uvs, _normals, atlas = tag_quads(tag_map, cell_px=4)
    assert tris.shape == (4, 3)
    rng = np.random.default_rng(0)
    H, W = atlas.shape[:2]
    for k, tag in enumerate(tag_map):
        v, uv = verts[4 * k : 4 * k + 4].astype(np.float64), uvs[4 * k : 4 * k + 4].astype(np.float64)
        bm = tag_bitmap(tag_map.family, tag.id)
        half = tag.size * info.total_width / info.width_at_border / 2
        for a, b in rng.uniform(0.02, 0.98, size=(200, 2)):
            # bilinear over the quad's corners TL, TR, BR, BL
            w = np.array([(1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b])
            p_W, (u, vv) = w @ v, w @ uv
            p_A = tag.T_WA[:3, :3].T @ (p_W - tag.T_WA[:3, 3])
            col = int((p_A[0] + half) / (2 * half) * info.total_width)
            row = int((p_A[1] + half) / (2 * half) * info.total_width)
            if min(abs((p_A[0] + half) / (2 * half) * info.total_width % 1 - 0.5), 0.5) > 0.45:
                continue  # too close to a cell edge to call
            if min(abs((p_A[1] + half) / (2 * half) * info.total_width % 1 - 0.5), 0.5) > 0.45:
                continue
            texel = atlas[min(H - 1, int(vv * H)), min(W - 1, int(u * W)), 0]
            assert texel == bm[row, col], (tag.id, row, col)


@pytest.mark.parametrize(
    ("override", "match"),
    [({"mode": "bogus"}, "mode"), ({"image_jpeg_quality": 101}, "jpeg"), ({"nice": 40}, "nice")],
)
def test_bad_config_is_refused_naming_the_key(override: dict[str, object], match: str) -> None:
    """Steps: load the viz Config with one bad value. Result: ConfigError naming the key."""
    from tagvio.config import load_config
    from tagvio.errors import ConfigError

    with pytest.raises(ConfigError, match=match):
        load_config(Config, overrides=override)


def _row_times(dump: str, entity: str) -> list[str]:
    """First index column (capture_time) of every row of ``entity`` in a `rrd print -vvv` dump."""
    times, current = [], None
    for line in dump.splitlines():
        m = re.match(r"Chunk\(\S+\) with \d+ rows \(.*\) - (/\S+) -", line)
        if m:
            current = m.group(1)
        elif current == entity and line.startswith("│ │ row_"):
            times.append(line.split("┆")[1].strip())
    return times


def test_tag_outlines_are_drawn_on_their_own_frame(tmp_path: Path) -> None:
    """Steps: a 1 s flight at 20 Hz whose images are logged at 5 Hz; dump the .rrd rows.

    Result: the 2-D outline rows (image/tags) sit exactly at the capture times of the 5 logged
    images, never at the 15 frames whose images were not logged (they would be shifted).
    """
    tag_map = load_map(MAP)
    cam = CameraModel.simple(720, 480, 600.0, name=keys.DEFAULT_CAMERA)
    msgs = synthetic_flight(tag_map, cam, load_vehicle("qr01").T_BC, duration_s=1.0)
    out = tmp_path / "sync.rrd"
    write_rrd(out, tag_map, None, None, msgs, config=Config(image_rate_hz=5.0, textures=False))
    dump = subprocess.run(
        [RERUN, "rrd", "print", "-vvv", out], capture_output=True, text=True, check=True
    ).stdout
    images = _row_times(dump, "/world/body/camera/image")
    outlines = _row_times(dump, "/world/body/camera/image/tags")
    assert len(images) == 5
    # one row per logged image (a Clear when the image comes first, then its outlines at the
    # same time: the later row wins), none anywhere else
    assert set(outlines) == set(images)
