"""The refinement's initial camera poses (services/estimator/maprefine.py ``initial_cameras``).

Its frames are keyframes of a flight over a map that is millimetres off: a keyframe the
tracked solve gives no pose (every tag in view quarantined) is solved on its own.
Independent construction: four tags of a nominal map, one laid 10 mm
from where the map says; five frames see all four (the live estimator's quarantine leaves
the odd one out after three of them), then five frames from 0.2 m see that tag alone, as a
landed camera does. Every frame must get a pose, each within 15 mm of the truth.
"""

from __future__ import annotations

import numpy as np

from services.estimator.maprefine import initial_cameras
from tagvio.geometry import invert
from tests.services.estimator.helpers import CAM, det_from_pose, floor_map, looking_down

TAGS = [(400, 0.064, 0.0, 0.0), (401, 0.064, 0.1, 0.0), (402, 0.064, 0.0, 0.1), (403, 0.064, 0.1, 0.1)]


def test_every_frame_gets_a_pose_where_the_nominal_map_is_off():
    nominal = floor_map(TAGS)
    laid = floor_map([(i, s, x + (0.01 if i == 401 else 0.0), y) for i, s, x, y in TAGS])
    rng = np.random.default_rng(1)
    views = [(looking_down(0.05, 0.05, 0.6), [400, 401, 402, 403])] * 5 + [
        (looking_down(0.1, 0.0, 0.2), [401])
    ] * 5
    dets = [
        det_from_pose(laid, T_WC, ids, stamp_ns=10**18 + k * 50_000_000, noise=0.05, rng=rng)
        for k, (T_WC, ids) in enumerate(views)
    ]
    T_CW, _est = initial_cameras(nominal, CAM, dets)
    assert sorted(T_CW) == [int(d["stamp_ns"]) for d in dets]
    for (T_WC, _ids), d in zip(views, dets, strict=True):  # alone, the odd tag puts it 10 mm off
        err = np.linalg.norm(invert(T_CW[int(d["stamp_ns"])])[:3, 3] - T_WC[:3, 3])
        assert err < 0.015, err
