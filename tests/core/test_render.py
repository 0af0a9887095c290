"""The synthetic camera checked from outside: bare pupil-apriltags + OpenCV PnP on its frames.

The renderer traces rays through CameraModel.normalize; the checks here use only OpenCV's
forward projection (cv2.solvePnP / cv2.fisheye.solvePnP with the camera's distortion) and
the map's own corner coordinates, so a wrong sign, a half-pixel shift or a distortion
applied the wrong way round shows up as a pose error.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pupil_apriltags
import pytest
from conftest import REPO

from tagvio.camera_model import CameraModel, load_camera
from tagvio.geometry import exp_so3, invert, rotation_angle
from tagvio.render import Effects, Renderer, pixel_rays, pose_at
from tagvio.tagmap import Tag, TagMap, load_map

SEED_MAP = REPO / "configs" / "maps" / "seed-737.yaml"
FAMILY = "tagStandard41h12"


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _pose(h: float, tilt_deg: float, x: float = 2.41, y: float = 1.69) -> np.ndarray:
    """Camera h above the floor (z = -h in the z-down map), tilted by tilt_deg in total."""
    T = np.eye(4)
    # 0.6 / 0.8 split over two axes: |angle| of Ry(0.6 t) Rx(0.8 t) is t within 0.3 %
    T[:3, :3] = _ry(np.radians(0.6 * tilt_deg)) @ _rx(np.radians(0.8 * tilt_deg))
    T[:3, 3] = [x, y, -h]
    return T


@pytest.fixture(scope="module")
def seed_map() -> TagMap:
    return load_map(SEED_MAP)


@pytest.fixture(scope="module")
def cameras() -> dict[str, CameraModel]:
    return {
        # the shipped QR01 calibration (plumb_bob, k1 = 0.15, k2 = -0.30)
        "plumb_bob": load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml"),
        # a wide equidistant (fisheye) lens: 81 deg horizontal field of view
        "equidistant": CameraModel.simple(
            720, 480, 420.0, 421.0, 361.2, 238.4, dist=[0.05, -0.02, 0.01, -0.003], model="equidistant"
        ),
    }


@pytest.fixture(scope="module")
def renderers(seed_map: TagMap, cameras: dict[str, CameraModel]) -> dict[str, Renderer]:
    return {name: Renderer(seed_map, cam) for name, cam in cameras.items()}


@pytest.fixture(scope="module")
def detector() -> pupil_apriltags.Detector:
    return pupil_apriltags.Detector(families=FAMILY, quad_decimate=1.0)


def _solve(cam: CameraModel, obj: np.ndarray, img: np.ndarray) -> np.ndarray:
    """T_WC from 3-D map corners and their pixels, OpenCV only."""
    if cam.model == "equidistant":
        o, i = obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2)
        _, rv, tv = cv2.fisheye.solvePnP(o, i, cam.K, cam.D, flags=cv2.SOLVEPNP_SQPNP)
        _, rv, tv = cv2.fisheye.solvePnP(o, i, cam.K, cam.D, rv, tv, True, cv2.SOLVEPNP_ITERATIVE)
    else:
        _, rv, tv = cv2.solvePnP(obj, img, cam.K, cam.D, flags=cv2.SOLVEPNP_SQPNP)
        rv, tv = cv2.solvePnPRefineLM(obj, img, cam.K, cam.D, rv, tv)
    T_CW = np.eye(4)
    T_CW[:3, :3] = cv2.Rodrigues(rv)[0]
    T_CW[:3, 3] = tv.ravel()
    return invert(T_CW)


@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
@pytest.mark.parametrize("h", [0.5, 1.0, 1.7, 3.0])
@pytest.mark.parametrize("tilt", [0.0, 20.0])
def test_pose_from_rendered_frame(model, h, tilt, renderers, seed_map, detector) -> None:
    """Render the 737-tag map (noise off), detect, PnP over all corners: the pose comes back.

    1. render from T_WC (camera h above the floor, optical axis down, tilted by `tilt`);
    2. detect with bare pupil-apriltags (its corners are +0.5 px: subtract it);
    3. drop tags touching the image border (clipped quads give wrong corners on real
       cameras too) and solvePnP over every remaining corner with the camera's distortion.
    Result: position within 2 mm, rotation within 0.1 deg; every decoded id is a map id
    whose projected centre is where it was found (no tag aliased into another code).
    """
    r = renderers[model]
    cam = r.camera
    T = _pose(h, tilt)
    frame = r.render(T)
    dets = detector.detect(frame)
    T_CW = invert(T)
    for d in dets:
        tag = seed_map.get(d.tag_id)
        assert tag is not None, f"decoded id {d.tag_id} is not in the map"
        c = T_CW[:3, :3] @ tag.position + T_CW[:3, 3]
        centre = cam.project(c[None])[0]
        assert np.linalg.norm(d.center - 0.5 - centre) < 3.0, f"id {d.tag_id} decoded at the wrong place"
    inner = [
        d
        for d in dets
        if np.all(d.corners - 0.5 >= 5) and np.all(d.corners - 0.5 <= [cam.width - 6, cam.height - 6])
    ]
    assert len(inner) >= 6
    obj = np.concatenate([seed_map.corners_world(d.tag_id) for d in inner])
    px = np.concatenate([d.corners - 0.5 for d in inner])
    T_est = _solve(cam, obj, px)
    dp_mm = np.linalg.norm(T_est[:3, 3] - T[:3, 3]) * 1e3
    da_deg = np.degrees(rotation_angle(T_est[:3, :3], T[:3, :3]))
    assert dp_mm < 2.0, f"{model} h={h} tilt={tilt}: position error {dp_mm:.3f} mm ({len(inner)} tags)"
    assert da_deg < 0.1, f"{model} h={h} tilt={tilt}: rotation error {da_deg:.4f} deg"


@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
def test_ray_grid_reprojects_to_pixel_centres(model, renderers) -> None:
    """Each output pixel's ray, projected with OpenCV's forward model, lands on that pixel's centre."""
    r = renderers[model]
    cam = r.camera
    rng = np.random.default_rng(0)
    rows = rng.integers(0, cam.height, 500)
    cols = rng.integers(0, cam.width, 500)
    rays = np.c_[r._nx[rows, cols], r._ny[rows, cols], np.ones(500)].astype(np.float64)
    px = cam.project(rays)
    # float32 storage of the normalized grid: ~1e-7 relative, well below 1e-3 px
    assert np.abs(px - np.c_[cols, rows]).max() < 1e-3


def _add_turned_floor_tag(tags: dict[int, Tag]) -> None:
    """Tag 2002 on the floor turned 30 deg about z (drawn into the floor texture through its own
    homography), replacing the L tag 150 that was there (its 0.23 m print would cover it)."""
    c, s_ = np.cos(np.radians(30)), np.sin(np.radians(30))
    T = np.eye(4)
    T[:3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
    T[:3, 3] = [2.811, 1.716, 0.0]
    tags[2002] = Tag(2002, 0.09, T)
    del tags[150]


def test_tags_in_general_pose(seed_map, detector) -> None:
    """Tags off the floor plane (tilted 40 and -35 deg, raised 0.3 m) are drawn where they project.

    Each is its own plane (own texture and homography) composited over the floor; a floor
    tag turned 30 deg about z is drawn into the floor texture. The detector finds all
    three with corners within 0.5 px of the OpenCV projection of the map corners.
    """
    tags = dict(seed_map.tags)
    for i, (tid, ang) in enumerate([(2000, 40.0), (2001, -35.0)]):
        T = np.eye(4)
        T[:3, :3] = _rx(np.radians(ang))
        T[:3, 3] = [2.2 + 0.4 * i, 1.45, -0.3]
        tags[tid] = Tag(tid, 0.15, T)
    _add_turned_floor_tag(tags)
    m = TagMap(seed_map.family, seed_map.frame, tags)
    cam = CameraModel.simple(720, 480, 600.0, dist=[-0.1, 0.02, 0.0, 0.0, 0.0])
    r = Renderer(m, cam)
    assert r.planes == 3
    T = _pose(1.3, 0.0)
    frame = r.render(T)
    found = {d.tag_id: d for d in detector.detect(frame)}
    T_CW = invert(T)
    for tid in (2000, 2001, 2002):
        assert tid in found
        c = m.corners_world(tid) @ T_CW[:3, :3].T + T_CW[:3, 3]
        assert np.abs(found[tid].corners - 0.5 - cam.project(c)).max() < 0.5


def test_an_extra_print_of_an_id_is_drawn_over_the_mat(seed_map, detector) -> None:
    """``extra``: a second print of tag 149 lying 1 mm above the mat over tag 148.

    The map keeps one 149 (TagMap's contract); the frame shows both prints: the detector
    finds 149 twice, each within 0.5 px of the OpenCV projection of its own corners, and
    no longer finds 148 (covered by the print's paper).
    """
    real = seed_map.tags[149]
    T = np.array(real.T_WA, dtype=np.float64)
    T[:3, 3] = [2.081, 1.716, -0.001]
    second = Tag(149, real.size, T)
    cam = CameraModel.simple(720, 480, 600.0)
    T_WC = _pose(0.8, 0.0, x=2.26, y=1.716)
    frame = Renderer(seed_map, cam, extra=[second]).render(T_WC)
    found = detector.detect(frame)
    ids = [d.tag_id for d in found]
    assert ids.count(149) == 2 and 148 not in ids, sorted(ids)
    T_CW = invert(T_WC)
    for tag in (real, second):
        px = cam.project(tag.corners_world() @ T_CW[:3, :3].T + T_CW[:3, 3])
        err = min(np.abs(d.corners - 0.5 - px).max() for d in found if d.tag_id == 149)
        assert err < 0.5, err
    assert len(seed_map) == 737 and seed_map.tags[149] is real


def test_far_view_never_aliases(seed_map, sweep_base) -> None:
    """From 3.0 and 4.5 m the small tags blur away; nothing decodes as a tag that is not there."""
    r = sweep_base
    cam = r.camera
    for h in (3.0, 4.5):
        T = _pose(h, 10.0)
        frame = r.render(T)
        T_CW = invert(T)
        for d in pupil_apriltags.Detector(families=FAMILY, quad_decimate=2.0).detect(frame):
            tag = seed_map.get(d.tag_id)
            assert tag is not None
            centre = cam.project((T_CW[:3, :3] @ tag.position + T_CW[:3, 3])[None])[0]
            assert np.linalg.norm(d.center - 0.5 - centre) < 3.0


def test_deterministic_for_a_seed(seed_map) -> None:
    """Same seed and frame index: identical bytes; another seed or index: different noise."""
    cam = CameraModel.simple(360, 240, 300.0)
    fx = Effects(noise_sigma=4.0, shot_noise=0.2, gain_jitter=0.05, vignetting=0.2)
    T = _pose(1.0, 5.0)
    a = Renderer(seed_map, cam, fx, seed=7)
    b = Renderer(seed_map, cam, fx, seed=7)
    c = b.with_effects(fx, seed=8)
    fa = [a.render(T) for _ in range(3)]
    fb = [b.render(T) for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb, strict=True))
    assert not np.array_equal(fa[0], fa[1])  # a new index draws new noise
    assert not np.array_equal(fa[0], c.render(T, index=0))
    assert np.array_equal(fa[2], b.render(T, index=2))


def _count(renderer: Renderer, det: pupil_apriltags.Detector, T, v=None, w=None, n: int = 2) -> float:
    return sum(len(det.detect(renderer.render(T, v_W=v, w_C=w))) for _ in range(n)) / n


def _with(base: Renderer, fx: Effects) -> Renderer:
    return base.with_effects(fx)


@pytest.fixture(scope="module")
def sweep_base(seed_map) -> Renderer:
    return Renderer(seed_map, CameraModel.simple(720, 480, 600.0), seed=3)


@pytest.mark.parametrize(
    ("what", "levels"),
    [
        ("noise", [0.0, 45.0, 70.0, 100.0]),
        ("blur", [0.0, 1.0, 2.0, 4.0]),
        ("rolling_shutter", [0.0, 0.03, 0.06, 0.1]),
    ],
)
def test_effects_change_the_frame_and_lower_detections(what, levels, sweep_base) -> None:
    """Each effect changes the pixels and, as it grows, detections never rise and end lower.

    noise: Gaussian sigma in DN; blur: speed (m/s) along x with a 10 ms exposure; rolling
    shutter: readout time (s) at 3 m/s along x and 2 rad/s about the camera x axis.
    """
    det = pupil_apriltags.Detector(families=FAMILY, quad_decimate=2.0)
    T = _pose(1.2, 0.0)
    clean = sweep_base.render(T)
    counts = []
    for lv in levels:
        v = w = None
        if what == "noise":
            fx = Effects(noise_sigma=lv)
        elif what == "blur":
            fx = Effects(exposure_s=0.01)
            v = np.array([lv, 0.0, 0.0])
        else:
            fx = Effects(rolling_shutter_s=lv, motion_blur=False)
            v, w = np.array([3.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0])
        r = _with(sweep_base, fx)
        frame = r.render(T, v_W=v, w_C=w)
        if lv > 0:
            assert np.abs(frame.astype(int) - clean).mean() > 2.0, f"{what}={lv} did not change the frame"
        counts.append(_count(r, det, T, v, w))
    assert all(b <= a for a, b in itertools.pairwise(counts)), f"{what}: {counts}"
    assert counts[-1] < counts[0] * 0.9, f"{what}: {counts}"


def test_motion_blur_samples_follow_the_image_motion(sweep_base) -> None:
    """Blur length in px = speed * exposure * f / depth; one sub-frame per pixel, capped."""
    r = _with(sweep_base, Effects(exposure_s=0.01, max_blur_samples=64))
    T = _pose(1.2, 0.0)
    n = r._blur_samples(T, np.array([0.6, 0.0, 0.0]), None)
    # 0.6 m/s * 0.01 s * 600 px / 1.2 m = 3 px -> 3 sub-frames (4 when rounding tips it over)
    assert n in (3, 4)
    assert _with(sweep_base, Effects(exposure_s=0.01))._blur_samples(T, np.array([9.0, 0, 0]), None) == 16


def test_pose_at_constant_velocity() -> None:
    """pose_at integrates v_W in the map frame and w_C about the camera's own axes."""
    T = _pose(1.0, 0.0)
    T1 = pose_at(T, 0.5, np.array([1.0, 2.0, 0.0]), np.array([0.0, 0.0, np.pi]))
    assert np.allclose(T1[:3, 3], T[:3, 3] + [0.5, 1.0, 0.0])
    # half a turn about the optical axis in 0.5 s at pi rad/s = pi/2
    assert np.isclose(np.degrees(rotation_angle(T1[:3, :3], T[:3, :3])), 90.0)
    assert np.allclose(T1[:3, :3][:, 2], T[:3, :3][:, 2])


def test_effects_validation() -> None:
    with pytest.raises(ValueError, match="noise_sigma"):
        Effects(noise_sigma=-1.0)
    with pytest.raises(ValueError, match="vignetting"):
        Effects(vignetting=1.0)


def test_effects_from_a_scenario_camera_section() -> None:
    """A DESIGN.md scenario ``camera:`` mapping gives its effects; intrinsics keys are ignored."""
    section = {
        "width": 720,
        "fx": 600,
        "rate_hz": 20,
        "exposure_s": 0.008,
        "noise_sigma": 2.0,
        "vignetting": 0.2,
    }
    fx = Effects.from_mapping(section)
    assert (fx.exposure_s, fx.noise_sigma, fx.vignetting, fx.rolling_shutter_s) == (0.008, 2.0, 0.2, 0.0)


def test_fast_motion_blur_matches_exact_sub_frames(sweep_base) -> None:
    """Interpolated sub-frame maps (single-plane fast path) vs every sub-frame traced exactly.

    At 1 m/s and 1 rad/s over 8 ms from 1.2 m the two frames differ by under 1 DN on
    average and under 12 DN anywhere (the neglected term is second order in the motion).
    """
    r = sweep_base.with_effects(Effects(exposure_s=0.008))
    T = _pose(1.2, 10.0)
    v, w = np.array([1.0, 0.2, 0.3]), np.array([0.5, 0.3, 1.0])
    fast = r.render(T, v_W=v, w_C=w)
    n = r._blur_samples(T, v, w)
    assert n > 2
    offsets = [((k + 0.5) / n - 0.5) * 0.008 for k in range(n)]
    exact = np.mean([r._geometry(T, dt, 0.0, v, w).astype(np.float32) for dt in offsets], axis=0)
    diff = np.abs(fast.astype(np.float32) - exact)
    assert diff.mean() < 1.0
    assert diff.max() < 12.0


def test_oblique_view_takes_a_mip_level_per_pixel(sweep_base, seed_map) -> None:
    """Looking 60 deg off nadir the footprint spans ~5 mip levels: near rows stay sharp, far
    rows are averaged, and still no tag decodes as one that is not there."""
    r = sweep_base
    cam = r.camera
    T = np.eye(4)
    T[:3, :3] = _rx(np.radians(-60.0))  # optical axis tilted towards +y (into the map)
    T[:3, 3] = [2.4, 0.3, -1.0]
    plane = r._planes[0]
    levels = r._pixel_levels(plane, r._homographies(plane, T[None])[0], len(plane.levels) - 1)
    assert levels is not None and levels.max() - levels.min() >= 2
    assert levels[0].mean() < levels[-1].mean()  # image top = near floor = finer level
    frame = r.render(T)
    # against one level for the whole frame, the near (top) rows keep more contrast
    single = r._sample(
        plane, r._maps(plane, T[None], None, slice(None), slice(None))[0], int(levels.mean()), None
    )
    near = slice(0, 120)
    assert (
        np.abs(np.diff(frame[near].astype(int), axis=1)).mean()
        > np.abs(np.diff(single[near].astype(int), axis=1)).mean()
    )
    T_CW = invert(T)
    dets = pupil_apriltags.Detector(families=FAMILY, quad_decimate=1.0).detect(frame)
    assert len(dets) > 20
    for d in dets:
        tag = seed_map.get(d.tag_id)
        assert tag is not None
        c = T_CW[:3, :3] @ tag.position + T_CW[:3, 3]
        assert c[2] > 0 and np.linalg.norm(d.center - 0.5 - cam.project(c[None])[0]) < 3.0


def test_warm_up_changes_no_frame(seed_map) -> None:
    """warm_up (a restarted camera service's first-frame work, done ahead) is invisible:
    the frames that follow, noise included, are those of a renderer that never warmed up."""
    cam = CameraModel.simple(360, 240, 300.0, dist=[0.1, -0.05, 0.0, 0.0, 0.0])
    fx = Effects(noise_sigma=2.0, vignetting=0.2, shot_noise=0.1)
    cold, warm = Renderer(seed_map, cam, fx, seed=3), Renderer(seed_map, cam, fx, seed=3)
    warm.warm_up()
    assert warm.index == 0
    for h in (1.0, 1.5):
        assert np.array_equal(cold.render(_pose(h, 5.0)), warm.render(_pose(h, 5.0)))


def test_paper_without_warps_equals_the_warped_paper(seed_map, monkeypatch) -> None:
    """The fast paper (axis-aligned tags drawn from separable cell weights, no warp) against
    the reference construction (every tag through raster.draw_tag's warpPerspective).

    The map: the seed floor (737 axis-aligned tags in 4 sizes and 2 half-mm phases), a
    floor tag turned 30 deg (always warped), and a tilted plane of two tags (the second one
    axis-aligned in that plane up to rounding). Every mip level of every plane is within
    1 DN of the reference (measured: identical). Both draw the turned tag without
    supersampling, as draw_tag alone does (the separable path reproduces draw_tag, not the
    supersampled warp of test_slightly_turned_tags_are_drawn_by_area).
    """
    import tagvio.render as render

    monkeypatch.setattr(render, "_SUPERSAMPLE", 1)
    tags = dict(seed_map.tags)
    for tid, dx in ((2000, 0.0), (2001, 0.2)):
        T = np.eye(4)
        T[:3, :3] = _rx(np.radians(40.0))
        T[:3, 3] = np.array([2.2, 1.45, -0.3]) + dx * T[:3, 0]
        tags[tid] = Tag(tid, 0.15, T)
    _add_turned_floor_tag(tags)
    m = TagMap(seed_map.family, seed_map.frame, tags)
    cam = CameraModel.simple(64, 48, 60.0)
    fast = Renderer(m, cam)
    monkeypatch.setattr(render, "is_axis_aligned", lambda H: np.zeros(len(H), dtype=bool))
    ref = Renderer(m, cam)
    assert fast.planes == ref.planes == 2
    for p_fast, p_ref in zip(fast._planes, ref._planes, strict=True):
        assert (p_fast.a0, p_fast.b0, p_fast.texel_m) == (p_ref.a0, p_ref.b0, p_ref.texel_m)
        for a, b in zip(p_fast.levels, p_ref.levels, strict=True):
            diff = np.abs(a.astype(int) - b.astype(int))
            assert diff.max() <= 1, f"{np.count_nonzero(diff)} texels differ, by up to {diff.max()} DN"


def _turned_tags_corner_error(detector, monkeypatch, supersample: int) -> float:
    """Median RMS corner error (px) of 16 floor tags turned 0.1-0.5 deg, seen from 0.4-0.8 m."""
    import tagvio.render as render

    monkeypatch.setattr(render, "_SUPERSAMPLE", supersample)
    rng = np.random.default_rng(0)
    tags = {}
    for k in range(16):
        a = np.radians(rng.uniform(0.1, 0.5)) * rng.choice([-1, 1])
        T = np.eye(4)
        T[:3, :3] = exp_so3([0.0, 0.0, a])
        T[:3, 3] = [
            0.5 + 0.12 * (k % 4) + rng.uniform(0, 1e-3),
            0.5 + 0.12 * (k // 4) + rng.uniform(0, 1e-3),
            0,
        ]
        tags[400 + k] = Tag(400 + k, 0.064, T)
    m = TagMap(FAMILY, "map", tags)
    cam = CameraModel.simple(720, 480, 600.0)
    r = Renderer(m, cam)
    errors = []
    for h, d in ((0.45, 0.0), (0.5, 0.013), (0.4, -0.021), (0.8, 0.007)):
        T = _pose(h, 0.0, 0.68 + d, 0.68 - d)
        T_CW = invert(T)
        for det in detector.detect(r.render(T)):
            c = m.corners_world(det.tag_id) @ T_CW[:3, :3].T + T_CW[:3, 3]
            errors.append(np.sqrt(((det.corners - 0.5 - cam.project(c)) ** 2).sum(axis=1).mean()))
    assert len(errors) >= 30
    return float(np.median(errors))


def test_slightly_turned_tags_are_drawn_by_area(detector, monkeypatch) -> None:
    """A misprinted map's tags (turned a fraction of a degree) are drawn by area, not point-sampled.

    draw_tag samples the bitmap at texel centres: an edge nearly along a texel row crosses
    the texels at one phase for its whole length, and lands up to a quarter texel off, the
    same in every frame. Supersampled 4 x 4 per texel, the corners come back nearer the
    projection of the map's corners (measured median 0.173 px against 0.230 px).
    """
    area = _turned_tags_corner_error(detector, monkeypatch, 4)
    point = _turned_tags_corner_error(detector, monkeypatch, 1)
    assert area < 0.85 * point, (area, point)


@pytest.mark.parametrize(
    ("cam", "folds"),
    [
        (load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml"), False),
        (
            CameraModel.simple(
                720, 480, 420.0, 421.0, 361.2, 238.4, dist=[0.05, -0.02, 0.01, -0.003], model="equidistant"
            ),
            False,
        ),
        (CameraModel.simple(720, 480, 500.0, dist=[0.1, -0.2, 0.001, 0.002, 0.0]), False),  # tangential
        (CameraModel.simple(720, 480, 300.0, dist=[-0.3, 0.1, 0.0, 0.0, -0.02]), True),
    ],
    ids=["qr01-picam", "equidistant", "tangential", "folding"],
)
def test_pixel_rays_are_camera_normalize(cam, folds) -> None:
    """The renderer's ray table (Newton on the distorted radius) against CameraModel.normalize.

    Where OpenCV's iteration converges (every pixel of the shipped calibrations) the rays
    agree to 1e-9 (measured ~2e-13); everywhere else each ray projects back onto its pixel
    centre within 1e-6 px, or, beyond the fold of a strongly distorted lens (the corners
    of the last case, where distortion is not invertible), is normalize's own answer.
    """
    nx, ny = pixel_rays(cam)
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    pix = np.stack([jj.ravel(), ii.ravel()], axis=1).astype(np.float64)
    rays = np.stack([nx.ravel(), ny.ravel()], axis=1)
    ref = cam.normalize(pix)
    err = np.linalg.norm(cam.distort_normalized(rays) - pix, axis=1)
    err_ref = np.linalg.norm(cam.distort_normalized(ref) - pix, axis=1)
    same = np.linalg.norm(rays - ref, axis=1) < 1e-9
    assert np.all(same[err_ref < 1e-9])
    fallback = np.all(rays == ref, axis=1) & (err > 1e-6)
    assert np.all(same | (err < 1e-6) | fallback)
    assert np.any(fallback) == folds
