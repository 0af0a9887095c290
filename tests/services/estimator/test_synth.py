"""services.estimator.synth.visible_corners: what a synthetic view contains."""

from __future__ import annotations

import numpy as np

from services.estimator.synth import visible_corners
from tagvio.camera_model import load_camera
from tagvio.tagmap import Tag, build_map
from tests.conftest import REPO

CAM = load_camera(REPO / "configs" / "cameras" / "qr01-picam.yaml")


def test_a_tag_outside_the_lens_range_is_not_folded_into_view():
    """The seed camera's polynomial maps rays far off-axis back into the image; such a tag is not seen.

    Independent construction: walk a ray outward along x at 1 m depth; the first offset
    where the distorted pixel x stops growing is the fold. A tag well beyond it projects
    inside the image (checked) but must not be reported; a tag near the centre must be.
    """
    xs = np.linspace(0.0, 3.0, 3001)
    u = CAM.project(np.stack([xs, np.zeros_like(xs), np.ones_like(xs)], axis=1))[:, 0]
    fold = xs[int(np.argmax(np.diff(u) <= 0))]
    assert 0.3 < fold < 3.0
    T_WC = np.diag([1.0, 1.0, 1.0, 1.0])  # camera at the map origin looking along +z
    far = next(
        x
        for x in np.arange(fold + 0.3, 3.0, 0.05)
        if (lambda p: ((p >= 5) & (p <= [CAM.width - 6, CAM.height - 6])).all())(
            CAM.project(np.array([[x + dx, dy, 1.0] for dx in (-0.02, 0.02) for dy in (-0.02, 0.02)]))
        )
    )
    tags = []
    for tid, x in ((1, 0.0), (2, far)):
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 1.0]
        tags.append(Tag(tid, 0.04, T))
    vis = visible_corners(build_map(tags), CAM, T_WC)
    assert set(vis) == {1}
