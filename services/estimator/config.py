"""Estimator configuration: one frozen dataclass, the seed's parameter names translated.

``Config`` holds the service settings (which estimator, where the map and camera come
from) and every method parameter. A seed ``apriltag_virtual_map.yaml`` (a ROS 2 parameter
file of the original node) loads as an estimator config through :func:`translate_seed`:
its filter flags become an estimator spec (``iqr+fir``, ``jbo``, ...), its map keys make
the same file the map, and its camera angles/offset become T_CB.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from tagvio.config import coerce
from tagvio.errors import ConfigError


@dataclass(frozen=True)
class Params:
    """Parameters of every estimator method (each method reads the ones it needs).

    Thesis methods (thesis section 3.6, seed names where they exist):
        frame_weight: weights of the size classes S, M, L, XL (area-proportional).
        iqr_quantile: lower quantile of the weighted IQR (0.25 = quartiles; the seed's
            ``iqr_boundaries`` maps here).
        iqr_k: fence factor: keep Q1 - k*IQR <= x <= Q3 + k*IQR on every axis.
        iqr_tolerance_m: extra fence margin (m) so near-identical positions are not rejected.
        euc_dist_max: first EUC threshold (m), distance to the EKF body position.
        euc_dist_to_increase: threshold increment per EUC iteration (m).
        euc_outlier_ratio: minimum kept/total ratio that ends the EUC loop.
        euc_dist_iteration: iteration limit; reaching it keeps every tag (flagged).
        euc_use_ekf: reference = latest EKF odometry (else the previous output pose).
        euc_ekf_max_age_s: ignore EKF odometry older than this (0 = any age).
        two_size_classes: how many of the largest size classes present ``two-size`` keeps.
        fir_weight: FIR taps, index 0 = oldest sample, last = newest.
        fir_reset_gap_s: a gap longer than this between poses empties the FIR buffer.
        pos_sigma_floor_m / rot_sigma_floor_rad: lower bounds of the thesis methods'
            reported standard deviations (their covariance is an empirical spread).

    multitag (joint solve over all corners):
        sigma_px: corner noise (px, 1-sigma) that scales the covariance.
        robust_loss: ``huber`` | ``cauchy`` | ``none``; robust_scale_px: its scale.
        reject_px: a tag whose worst corner residual exceeds this after the joint solve
            is rejected (misdecoded id, wrong map entry, occluded corner).
        max_iter: Levenberg-Marquardt iterations per solve.
        max_hypothesis_tags: hypotheses come from this many tags (the largest in the image).
        max_score_tags: hypotheses are scored on the corners of at most this many tags.
        raw_pixel_metric: measure corner residuals in raw (distorted) pixels through the
            local undistortion Jacobian (the ML weighting for a distorting lens).
        ambiguity_ratio_max: a lone tag with err_best/err_alt above this is ambiguous.
        prior_max_age_s: a previous pose younger than this may resolve a lone tag.
        temporal: ``none`` | ``fir`` (after the solve, uses fir_weight) | ``cv``
            (constant-velocity Kalman filter on position, cv_accel_sigma m/s^2).

    Every method (the jump gate, jumpgate.py):
        jump_gate_m / jump_gate_rad: a pose this far from the previous one (within
            prior_max_age_s) counts as a jump (0 disables).
        jump_confirm_frames: a jump is published, with reset_counter + 1, only once this
            many consecutive frames agree on it; until then the frames give no pose. The
            first pose after prior_max_age_s without one also increments reset_counter.
        jump_min_tags (multitag): a pose beyond the gate from the motion prior (the EKF or
            the track, jumpgate.py) on fewer inlier tags never confirms while the track
            lives; multitag then solves on the tags that agree with the prior, if any.
        prior_ekf_max_age_s (multitag): the autopilot's odometry, once it agreed with an
            accepted pose, stays the prior this long after that pose (beyond prior_max_age_s).
        quarantine_frames (multitag): a tag whose corners all miss the accepted pose in
            this many consecutive frames (moved, duplicated, misdecoded: the map is wrong
            about it) is left out of the solve (0 disables);
            quarantine_release_frames: it rejoins after this many consecutive frames in
            which it fits the pose solved without it.
        relearn_frames (multitag): a quarantined tag seen beside relearn_min_tags or more
            inlier tags in this many consecutive frames that agree on where it is (each
            sample within Mahalanobis^2 relearn_chi2 of their fused position, relearn.py)
            is re-admitted at that re-learned pose, in memory (0 disables).
        contested_start_sigma_m (multitag): a track started without a motion prior while a
            tag in view contradicts it publishes no pose (flag ``contested_start``) until a
            frame's largest position sigma is at most this, or two or more tags agree and no
            tag in view contradicts them (0 disables; off with the jump gate, as with
            ``--independent``).
    """

    frame_weight: tuple[float, float, float, float] = (1.0, 4.0, 16.0, 64.0)
    iqr_quantile: float = 0.25
    iqr_k: float = 1.5
    iqr_tolerance_m: float = 0.0
    euc_dist_max: float = 0.05
    euc_dist_to_increase: float = 0.01
    euc_outlier_ratio: float = 0.3
    euc_dist_iteration: int = 30
    euc_use_ekf: bool = True
    euc_ekf_max_age_s: float = 1.0
    two_size_classes: int = 2
    fir_weight: tuple[float, ...] = (1.0, 2.0, 2.0, 3.0, 3.0)
    fir_reset_gap_s: float = 0.5
    pos_sigma_floor_m: float = 0.005
    rot_sigma_floor_rad: float = 0.005
    sigma_px: float = 0.5
    robust_loss: str = "cauchy"
    robust_scale_px: float = 2.0
    reject_px: float = 3.0
    max_iter: int = 10
    raw_pixel_metric: bool = True
    max_hypothesis_tags: int = 8
    max_score_tags: int = 48
    ambiguity_ratio_max: float = 0.5
    prior_max_age_s: float = 0.5
    jump_gate_m: float = 0.3
    jump_gate_rad: float = 0.5
    jump_confirm_frames: int = 2
    jump_min_tags: int = 3
    prior_ekf_max_age_s: float = 3.0
    quarantine_frames: int = 3
    quarantine_release_frames: int = 5
    relearn_frames: int = 30
    relearn_min_tags: int = 2
    relearn_chi2: float = 16.0
    contested_start_sigma_m: float = 0.015
    temporal: str = "none"
    cv_accel_sigma: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 < self.iqr_quantile < 0.5:
            raise ValueError(f"iqr_quantile must be in (0, 0.5), got {self.iqr_quantile}")
        if not self.fir_weight or any(w <= 0 for w in self.fir_weight):
            raise ValueError("fir_weight must be a non-empty list of positive weights")
        if any(w <= 0 for w in self.frame_weight):
            raise ValueError("frame_weight must hold 4 positive weights (S, M, L, XL)")
        if self.robust_loss not in ("huber", "cauchy", "none"):
            raise ValueError(f"robust_loss must be huber, cauchy or none, got {self.robust_loss!r}")
        if min(self.jump_min_tags, self.quarantine_release_frames) < 1 or self.quarantine_frames < 0:
            raise ValueError(
                "jump_min_tags and quarantine_release_frames must be >= 1, quarantine_frames >= 0"
            )
        if self.relearn_frames < 0 or self.relearn_min_tags < 1 or self.relearn_chi2 <= 0:
            raise ValueError("relearn_frames must be >= 0, relearn_min_tags >= 1, relearn_chi2 > 0")
        if self.contested_start_sigma_m < 0:
            raise ValueError(f"contested_start_sigma_m must be >= 0, got {self.contested_start_sigma_m}")
        if self.jump_confirm_frames < 1:
            raise ValueError(f"jump_confirm_frames must be >= 1, got {self.jump_confirm_frames}")
        if self.temporal not in ("none", "fir", "cv"):
            raise ValueError(f"temporal must be none, fir or cv, got {self.temporal!r}")
        if self.sigma_px <= 0 or self.reject_px <= 0 or self.robust_scale_px <= 0:
            raise ValueError("sigma_px, reject_px and robust_scale_px must be positive")
        if min(self.euc_dist_iteration, self.two_size_classes, self.max_iter, self.max_hypothesis_tags) < 1:
            raise ValueError("euc_dist_iteration, two_size_classes and max_iter must be >= 1")


PARAM_NAMES = frozenset(f.name for f in dataclasses.fields(Params))


def make_params(values: dict[str, Any] | None, where: str = "params") -> Params:
    """Params from a mapping, type-checked; unknown keys raise ConfigError naming them."""
    values = dict(values or {})
    unknown = sorted(set(values) - PARAM_NAMES)
    if unknown:
        raise ConfigError(f"{where}: unknown estimator parameter(s) {unknown}; known: {sorted(PARAM_NAMES)}")
    hints = {f.name: f.type for f in dataclasses.fields(Params)}
    import typing

    types = typing.get_type_hints(Params)
    kwargs = {k: coerce(v, types[k], f"{where}: {k}") for k, v in values.items() if k in hints}
    try:
        return Params(**kwargs)
    except ValueError as err:
        raise ConfigError(f"{where}: {err}") from err


@dataclass(frozen=True)
class Config:
    """The estimator service's settings (``--config FILE``, ``--set key=value``).

    Attributes:
        name: instance name; publishes VisionPose on ``tagvio/<v>/vo/<name>``.
        estimator: method spec, e.g. ``multitag``, ``iqr+fir``, ``two-size+iqr``.
        map: tag map file (native or seed); required.
        vehicle_model: vehicle preset or file giving T_BC (None: body = camera).
        camera: camera file for multitag (None: take CameraInfo from the bus).
        camera_name: the camera whose CameraInfo is used.
        roll_cam, pitch_cam, yaw_cam, offset_camera_body: seed extrinsics; when given
            they override the vehicle's T_BC (R_CB = Rx Ry Rz in degrees, offset = body
            origin in camera coordinates).
        params: estimator parameters (see Params); seed names are translated into it.
    """

    name: str = "main"
    estimator: str = "multitag"
    map: str | None = None
    vehicle_model: str | None = "qr01"
    camera: str | None = None
    camera_name: str = "down"
    roll_cam: float | None = None
    pitch_cam: float | None = None
    yaw_cam: float | None = None
    offset_camera_body: tuple[float, float, float] | None = None
    params: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        make_params(self.params, "params")


# Seed parameters that have no meaning here (visualisation, ROS frames, V4 options we do not copy).
SEED_PARAMS: tuple[str, ...] = (
    "frame_weight",
    "euc_dist_max",
    "euc_dist_to_increase",
    "euc_outlier_ratio",
    "euc_dist_iteration",
    "euc_use_ekf",
    "fir_weight",
)
"""Seed parameters passed through to the methods' params under the same names."""

SEED_IGNORED = frozenset(
    {
        "debug",
        "graphics_on",
        "camera_frame",
        "offset_body_camera",
        "chordal_averaging",
        "dynamic_weighting",
        "tag_ids",
        "tags_locations_XL",
        "tags_locations_L",
        "tags_locations_M",
        "tags_locations_S",
        "use_sim_time",
    }
)

_V4_FILTERS = {0: [], 1: ["two-size"], 2: ["euc"], 3: ["iqr"], 4: ["iqr"], 5: ["iqr"], 6: ["iqr"]}


_SEED_KEYS = frozenset(
    {
        "just_bigger_one",
        "just_two_size",
        "iqr_filter",
        "euc_dist_filter",
        "outliers_filter_choice",
        "limit_to_big_sizes",
        "fir",
        "tag_ids",
        "iqr_boundaries",
    }
)
"""Any of these marks a document as the original node's parameters."""
_ERA_V2_PLUS = frozenset(
    {"iqr_filter", "just_two_size", "euc_dist_filter", "frame_weight", "fir", "fir_weight"}
)
"""Keys that appeared with V2 (filters, averaging): a file with none of them is V0/V1."""


def _seed_filters(values: dict[str, Any], params: dict[str, Any], source: str) -> list[str]:
    """The estimator name's parts before ``+fir`` (V4 choices, else the V3 flags; see translate_seed)."""
    if values.get("just_bigger_one"):
        return ["jbo"]
    parts: list[str] = []
    limit = values.get("limit_to_big_sizes", 0)
    if limit in (1, 2):
        parts.append("two-size")
        params["two_size_classes"] = int(limit)
    if "outliers_filter_choice" in values:
        choice = values["outliers_filter_choice"]
        if choice not in _V4_FILTERS:
            raise ConfigError(f"{source}: outliers_filter_choice must be 0..6, got {choice!r}")
        for f in _V4_FILTERS[choice]:
            if f not in parts:
                parts.append(f)
    else:
        if values.get("just_two_size") and "two-size" not in parts:
            parts.append("two-size")
        if values.get("iqr_filter", "iqr_boundaries" in values):
            parts.append("iqr")
        if values.get("euc_dist_filter"):
            parts.append("euc")
    if not parts:
        # a V0/V1 file (no filtering or averaging keys at all) ran on one tag: jbo
        parts = ["mean"] if _ERA_V2_PLUS & set(values) else ["jbo"]
    return parts


def _seed_estimator(values: dict[str, Any], params: dict[str, Any], source: str) -> str:
    """The estimator name of a seed parameter file, e.g. ``two-size+iqr+fir``."""
    parts = _seed_filters(values, params, source)
    fir = values.get("fir", False)
    if fir is True or (isinstance(fir, int) and not isinstance(fir, bool) and fir in (1, 2)):
        parts.append("fir")
    return "+".join(parts)


def _seed_params(values: dict[str, Any]) -> dict[str, Any]:
    """The methods' params of a seed file: ``params`` as given, the seed names, the renamed ones."""
    params: dict[str, Any] = dict(values.get("params") or {})
    for k in SEED_PARAMS:
        if k in values:
            params[k] = values[k]
    if "euc_dist_to_sum" in values:  # the thesis' name for euc_dist_to_increase
        params["euc_dist_to_increase"] = values["euc_dist_to_sum"]
    if "iqr_boundaries" in values:
        params["iqr_quantile"] = values["iqr_boundaries"]
    return params


def translate_seed(values: dict[str, Any], source: str) -> dict[str, Any]:
    """Map the original node's parameters (V3 and V4 names) onto Config keys.

    - ``just_bigger_one`` -> ``jbo``; else the V3 flags in the V3 order
      ``just_two_size`` -> ``two-size``, ``iqr_filter`` -> ``iqr``, ``euc_dist_filter`` -> ``euc``;
      V4 ``limit_to_big_sizes`` 1/2 -> ``two-size`` with 1/2 classes and
      ``outliers_filter_choice`` 0..6 (4, 5 = mean/median distance and 6 = Interquartiles2
      map to ``iqr``); ``fir`` true/1/2 -> ``+fir`` (2, the EKF FIR, becomes the standard FIR).
    - ``iqr_boundaries`` -> ``iqr_quantile``; the other seed names keep their meaning.
    - ``tag_ids``/``tags_locations_*`` present -> ``map`` = this file.
    - a V0/V1 file (map and extrinsics only, no filter or averaging keys) -> ``jbo``, the
      one-tag behaviour of those versions; with averaging keys but no filter -> ``mean``.
    Non-seed documents pass through unchanged.
    """
    if not _SEED_KEYS & set(values):
        return values
    out: dict[str, Any] = {}
    for k in ("name", "estimator", "map", "vehicle_model", "camera", "camera_name"):
        if k in values:
            out[k] = values[k]
    if "tag_ids" in values and "map" not in out:
        out["map"] = source
    for k in ("roll_cam", "pitch_cam", "yaw_cam", "offset_camera_body"):
        if k in values:
            out[k] = values[k]
    params = _seed_params(values)
    if "estimator" not in out:
        out["estimator"] = _seed_estimator(values, params, source)
    unknown = set(values) - _SEED_KEYS - SEED_IGNORED - set(out) - {*SEED_PARAMS, "euc_dist_to_sum", "params"}
    for k in sorted(unknown):
        out[k] = values[k]  # let load_config name it as an unknown key
    if params:
        out["params"] = params
    return out
