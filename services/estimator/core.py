"""The estimator core: per-tag body poses, the Estimator interface, VisionPose messages.

Per tag i (DESIGN.md section 2)::

    T_WB,i = T_WA,i · T_AC,i · T_CB        T_AC,i = inv(T_CA,i) from the Detections poses

Everything here is pure (no Zenoh, no clocks read): an estimator takes a decoded
``tagvio.Detections/1`` dict and the latest ``tagvio.Odometry/1`` (or None) and returns a
``tagvio.VisionPose/1`` dict. compute_ms is the only wall-time figure (perf_counter).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from tagvio.geometry import (
    HAMILTON,
    QUAT_CONJUGATE_SIGNS,
    rot_to_quat,
    rot_to_quat_batch,
)
from tagvio.obs_kernel import body_poses, gather
from tagvio.tagmap import SEED_CLASSES, TagMap
from tagvio.wire import header

F64 = NDArray[np.float64]
VP = "tagvio.VisionPose/1"

_SEED_SIZES = np.array([size for _, _, size in reversed(SEED_CLASSES)])  # S, M, L, XL


_LOG_SEED_SIZES = np.log(_SEED_SIZES)
_SIZE_CLASS: dict[float, int] = {}  # memo: a map has a handful of distinct sizes


def size_class_index(size: float) -> int:
    """Index 0..3 (S, M, L, XL) of the seed size class nearest in log-size to ``size``."""
    c = _SIZE_CLASS.get(size)
    if c is None:
        c = int(np.argmin(np.abs(_LOG_SEED_SIZES - math.log(size))))
        if len(_SIZE_CLASS) < 4096:
            _SIZE_CLASS[size] = c
    return c


def size_weight(size: float, frame_weight: tuple[float, ...]) -> float:
    """Thesis weight of a tag: frame_weight of its size class, area-proportional beyond XL/S.

    Seed sizes get exactly frame_weight[class]. Other sizes (outside maps) are weighted by
    area relative to the nearest class: w = fw[c] * (size / size_c)^2.
    """
    c = size_class_index(size)
    return float(frame_weight[c]) * (size / float(_SEED_SIZES[c])) ** 2


def invert_many(T: F64) -> F64:
    """Inverse of rigid transforms (N, 4, 4)."""
    Ri = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T)
    out[:, :3, :3] = Ri
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Ri, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


@dataclass
class ObsSet:
    """The map tags of one Detections message, struct-of-arrays (N tags, ids ascending).

    Attributes:
        ids, sizes, weights: (N,) id, map size (m), thesis size weight.
        T_WA: (N, 4, 4) tag poses in the map.
        corners_world: (N, 4, 3) map-frame corners, C library order.
        corners_undist: (N, 4, 2) undistorted pixels (NaN where the message had none).
        T_CA: (N, 2, 4, 4) IPPE solutions best first; errs (N, 2) their RMS px (inf = none).
        T_WB: (N, 4, 4) body pose from the best solution (valid where has_pose).
        has_pose: (N,) bool. ambiguity: (N,) err_best / err_alt (1 = fully ambiguous).
        n_tags: tags in the message (including ids not in the map).
    """

    ids: NDArray[np.int64]
    sizes: F64
    weights: F64
    T_WA: F64
    corners_world: F64
    corners_undist: F64
    T_CA: F64
    errs: F64
    T_WB: F64
    has_pose: NDArray[np.bool_]
    ambiguity: F64
    n_tags: int
    q_WB: F64
    rows: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, np.intp))  # MapCache rows

    def __len__(self) -> int:
        return len(self.ids)

    def body_pq(self) -> tuple[F64, F64]:
        """Positions (N, 3) and quaternions (N, 4) of T_WB (rows without a pose are junk)."""
        if len(self) == 0:
            return np.zeros((0, 3)), np.zeros((0, 4))
        return self.T_WB[:, :3, 3].copy(), self.q_WB


class MapCache:
    """Per-map arrays looked up by id (T_WA, corners, size) so each frame does no map math.

    The per-tag values are stacked in arrays (one row per map tag) so a frame gathers its
    tags with one fancy index per array instead of stacking per-tag arrays.
    """

    def __init__(self, tag_map: TagMap, frame_weight: tuple[float, ...]) -> None:
        self.tag_map = tag_map
        tags = list(tag_map)
        self.row: dict[int, int] = {tag.id: i for i, tag in enumerate(tags)}
        m = len(tags)
        self.sizes = np.array([tag.size for tag in tags], dtype=np.float64).reshape(m)
        self.weights = np.array([size_weight(tag.size, frame_weight) for tag in tags]).reshape(m)
        self.T_WA = np.array([np.asarray(tag.T_WA, dtype=np.float64) for tag in tags]).reshape(m, 4, 4)
        self.corners = np.array([tag.corners_world() for tag in tags], dtype=np.float64).reshape(m, 4, 3)
        self.q_WA = rot_to_quat_batch(self.T_WA[:, :3, :3]) if m else np.zeros((0, 4))
        self.T_AW = invert_many(self.T_WA)
        # the map's position sigma per tag (m; 0 where it does not say), None for a map without any
        sig = [tag.sigma_m for tag in tags]
        self.sigma: F64 | None = (
            None
            if all(v is None for v in sig)
            else np.array([v or 0.0 for v in sig], dtype=np.float64).reshape(m)
        )
        self._q_CB: tuple[bytes, F64] | None = None
        self._q_map: tuple[bytes, F64] | None = None

    def get(self, tag_id: int) -> tuple[float, float, F64, F64, F64] | None:
        """(size, weight, T_WA, corners_world, q_WA) or None."""
        i = self.row.get(tag_id)
        if i is None:
            return None
        return float(self.sizes[i]), float(self.weights[i]), self.T_WA[i], self.corners[i], self.q_WA[i]

    def q_map(self, T_CB: F64) -> F64:
        """(M, 4, 4) per map tag: q_WB = q_map[i] @ q_CA = q_WA ⊗ conj(q_CA) ⊗ q_CB (cached per T_CB)."""
        key = T_CB.tobytes()
        if self._q_map is None or self._q_map[0] != key:
            q_CB = self.q_CB(T_CB)
            Rm = np.einsum("ijk,k->ij", HAMILTON, q_CB)  # v ⊗ q_CB = Rm @ v
            L = np.einsum("ijk,nj->nik", HAMILTON, self.q_WA)  # q_WA ⊗ v = L @ v
            self._q_map = (key, np.matmul(Rm, L) * QUAT_CONJUGATE_SIGNS)
        return self._q_map[1]

    def q_CB(self, T_CB: F64) -> F64:
        """Quaternion of T_CB (cached)."""
        key = T_CB.tobytes()
        if self._q_CB is None or self._q_CB[0] != key:
            self._q_CB = (key, rot_to_quat(T_CB[:3, :3]))
        return self._q_CB[1]


def _empty_obs(n_tags: int) -> ObsSet:
    """The ObsSet of a message with no map tag (``n_tags`` tags outside the map)."""
    z = np.zeros
    return ObsSet(
        z(0, np.int64), z(0), z(0), z((0, 4, 4)), z((0, 4, 3)), z((0, 4, 2)), z((0, 2, 4, 4)),
        z((0, 2)), z((0, 4, 4)), z(0, bool), z(0), n_tags, z((0, 4)),
    )  # fmt: skip


def _ambiguity(amb_l: list[Any], errs: F64) -> F64:
    """The messages' ambiguity ratios; where one is missing, err_best / err_alt (0 without both)."""
    if None not in amb_l:
        return np.array(amb_l, dtype=np.float64)
    # err_best / err_alt where both solutions exist (a tag without poses has inf / inf)
    e0, e1 = errs[:, 0], errs[:, 1]
    ok = np.isfinite(e0) & np.isfinite(e1) & (e1 > 0)
    fallback = np.divide(e0, e1, out=np.zeros(len(errs)), where=ok)
    return np.array([fallback[i] if a is None else a for i, a in enumerate(amb_l)], dtype=np.float64)


def observations(det: dict[str, Any], cache: MapCache, T_CB: F64) -> ObsSet:
    """The map tags of a Detections message as an ObsSet.

    Tags not in the map are skipped (they have no T_WA). A detection whose ``size_m``
    differs from the map's has its IPPE translations rescaled to the map size (a planar
    square's pose scales linearly with its size).

    The message is read and the poses composed by the compiled tagvio.obs_kernel (its
    docstring says why); the map values come from the cache's stacked arrays by one index.
    """
    tags = det.get("tags") or []
    rows, ids, arr, sd, amb_l = gather(tags, cache.row)
    n = len(rows)
    if n == 0:
        return _empty_obs(len(tags))
    sizes = cache.sizes[rows]
    errs = np.ascontiguousarray(arr[:, 7::8][:, :2])
    und = np.ascontiguousarray(arr[:, 16:]).reshape(n, 4, 2)
    scale = np.where((sd > 0) & (sd != sizes), sizes / np.where(sd > 0, sd, 1.0), 1.0)
    T_CA, T_WB, q_WB = body_poses(arr, scale, rows, cache.T_WA, T_CB, cache.q_map(T_CB))
    return ObsSet(
        ids, sizes, cache.weights[rows], cache.T_WA[rows], cache.corners[rows], und, T_CA, errs, T_WB,
        np.isfinite(errs[:, 0]), _ambiguity(amb_l, errs), len(tags), q_WB, rows,
    )  # fmt: skip


@dataclass
class Candidate:
    """A per-tag body pose and its verdict, as published in VisionPose.candidates.

    ``p`` (m) and ``q`` ([w, x, y, z]) of T_WB are the plain lists that go on the wire (made
    by one ``tolist`` per frame; the thesis methods stack them with ``np.array``).
    """

    id: int
    size: float
    weight: float
    p: list[float]
    q: list[float]
    inlier: bool = True
    reason: str = ""


def candidates_of(obs: ObsSet) -> list[Candidate]:
    """One Candidate (inlier, no reason yet) per observation with a pose."""
    p, q = obs.body_pq()
    keep = np.nonzero(obs.has_pose)[0]
    if len(keep) < len(obs):
        p, q = p[keep], q[keep]
    ids = obs.ids[keep].tolist()
    sizes = obs.sizes[keep].tolist()
    weights = obs.weights[keep].tolist()
    return [Candidate(*c) for c in zip(ids, sizes, weights, p.tolist(), q.tolist(), strict=True)]


@dataclass
class PoseOut:
    """What an estimator decided for one frame (turned into a VisionPose by :func:`vision_pose`)."""

    valid: bool = False
    p: F64 = field(default_factory=lambda: np.zeros(3))
    q: F64 = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    cov: F64 = field(default_factory=lambda: np.zeros((6, 6)))
    quality: int = -1
    n_used: int = 0
    n_tags: int = 0
    candidates: list[Candidate] = field(default_factory=list)


def vision_pose(
    det: dict[str, Any], estimator: str, out: PoseOut, *, reset_counter: int, compute_ms: float
) -> dict[str, Any]:
    """A VisionPose/1 dict stamped with the detections' capture time (seq/source set by the caller)."""
    msg = header(VP, stamp_ns=int(det.get("stamp_ns", 0)), seq=int(det.get("seq", 0)), source=estimator)
    # plain floats for the checks: a handful of numbers, where numpy's per-call cost dominates
    p = np.asarray(out.p, dtype=np.float64).tolist()
    q = np.asarray(out.q, dtype=np.float64).tolist()
    if out.valid and not (all(map(math.isfinite, p)) and all(map(math.isfinite, q))):
        out.valid = False  # a diverged solve never leaves as a pose
    if out.valid:
        cov = np.asarray(out.cov, dtype=np.float64)
        cov_l = (0.5 * (cov + cov.T)).reshape(-1).tolist()
        if not all(map(math.isfinite, cov_l)):
            cov_l = np.diag([1.0] * 6).reshape(-1).tolist()
    else:
        cov_l = [0.0] * 36
    msg.update(
        estimator=estimator[:64],
        valid=bool(out.valid),
        p=p if out.valid else [0.0, 0.0, 0.0],
        q=q if out.valid else [1.0, 0.0, 0.0, 0.0],
        cov=cov_l,
        quality=int(out.quality if out.valid else -1),
        n_used=int(out.n_used),
        n_tags=int(out.n_tags),
        reset_counter=int(reset_counter) % 256,
        compute_ms=float(max(0.0, compute_ms)),
        candidates=[  # the wire form of each Candidate (inline: a method call per candidate costs more)
            {
                "id": c.id,
                "p": c.p,
                "q": c.q,
                "inlier": bool(c.inlier),
                "reason": c.reason[:128],
                "size_m": float(c.size),
                "weight": float(c.weight),
            }
            for c in out.candidates
        ],
    )
    return msg


class Estimator(Protocol):
    """What every method implements: one VisionPose per Detections message."""

    name: str

    def update(self, det: dict[str, Any], ekf: dict[str, Any] | None) -> dict[str, Any]:
        """Estimate T_WB for one frame; ``ekf`` is the latest Odometry/1 or None."""
        ...

    def reset(self) -> None:
        """Forget all temporal state."""
        ...
