"""Configuration of the detector service (a frozen dataclass, loaded by tagvio.config.load_config).

The seed's apriltag_ros parameter file is accepted too: its names (``decimate``, ``blur``,
``threads``, ``refine-edges``, ``family: Standard41h12``) are translated by :func:`translate_seed`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tagvio.config import load_config
from tagvio.tagfamily import DEFAULT_FAMILY, FAMILIES

if TYPE_CHECKING:
    from tagvio.tagmap import TagMap

ENV_PREFIX = "TAGVIO_DETECTOR_"


@dataclass(frozen=True)
class Config:
    """Detector settings; every field has a default, units in the name or the comment.

    The AprilTag knobs keep the C library's meaning (apriltag.h):
    ``quad_decimate`` (>= 1) finds quads in an image decimated by this factor: faster,
    fewer small tags, corners still refined on the full image; ``quad_sigma`` (px) Gaussian
    blur of the segmentation image (helps noisy images, 0 = off); ``refine_edges`` snaps
    quad edges to strong gradients (recommended with decimation); ``decode_sharpening``
    sharpens the decoded bit samples (helps small tags, 0.25 upstream default);
    ``nthreads`` worker threads; ``max_hamming`` bit errors corrected (0..3; each step
    raises the false-positive rate, 3 needs hundreds of MB of decode tables for 41h12).
    """

    family: str = ""
    """Tag family; "" = the map's family, tagStandard41h12 without a map."""
    map: str = ""
    """Tag map file (native or seed); "" = query tagvio/<v>/map, no map if nobody serves one."""
    camera: str = "down"
    """Camera name: subscribes tagvio/<v>/camera/<camera>/image and .../info."""
    camera_file: str = ""
    """Calibration (ROS camera_info YAML) used until a CameraInfo message arrives."""
    tag_size: float = 0.0
    """Tag size (m) for every id when there is no map; 0 = unknown (no poses)."""
    quad_decimate: float = 2.0
    quad_sigma: float = 0.0
    refine_edges: bool = True
    decode_sharpening: float = 0.25
    nthreads: int = 1
    max_hamming: int = 2
    min_decision_margin: float = 0.0
    """Detections with a smaller decision margin are dropped (0 keeps all)."""
    poses: bool = True
    """Compute both IPPE poses per tag (needs a camera and a tag size)."""
    refine_iters: int = 1
    """Gauss-Newton iterations refining each IPPE solution on the pixel reprojection error
    (1 converges: the dt-apriltags rotation set moves < 0.2 deg with more; 0 = raw IPPE)."""
    ambiguity_floor_px: float = 0.0
    """ambiguity_ratio = max(err_best, floor) / max(err_alt, floor); 0 = the plain err_best / err_alt.
    Both solutions of a small or far tag may reproject far below the corner noise, making
    the plain ratio small though the pose is ambiguous; a floor near the corner noise
    (0.05-0.2 px on rendered frames, see bench_detector) makes such tags read as ambiguous."""
    validate_output: bool = False
    """Validate each Detections against the schema before publishing (about 1.5 ms per 50 tags
    here, 10x the encoding). Off: the core's messages are valid by construction (its tests
    validate them) and every receiver validates anyway (bad ones counted, never used)."""
    camera_info_timeout_s: float = 2.0
    """Timeout of each query for the latched CameraInfo (repeated until one arrives: after 50 ms,
    doubling to once a second)."""
    map_timeout_s: float = 1.0
    """How long the service waits for a map served on the bus when ``map`` is empty."""

    def __post_init__(self) -> None:
        if self.family and self.family not in FAMILIES:
            raise ValueError(f"family {self.family!r}: expected one of {', '.join(FAMILIES)}")
        if not (math.isfinite(self.quad_decimate) and self.quad_decimate >= 1.0):
            raise ValueError(f"quad_decimate must be >= 1, got {self.quad_decimate}")
        if not (math.isfinite(self.quad_sigma) and self.quad_sigma >= 0.0):
            raise ValueError(f"quad_sigma must be >= 0, got {self.quad_sigma}")
        if not (math.isfinite(self.decode_sharpening) and self.decode_sharpening >= 0.0):
            raise ValueError(f"decode_sharpening must be >= 0, got {self.decode_sharpening}")
        if not 1 <= self.nthreads <= 64:
            raise ValueError(f"nthreads must be in 1..64, got {self.nthreads}")
        if not 0 <= self.max_hamming <= 3:
            raise ValueError(f"max_hamming must be in 0..3, got {self.max_hamming}")
        if not 0 <= self.refine_iters <= 20:
            raise ValueError(f"refine_iters must be in 0..20, got {self.refine_iters}")
        if not (math.isfinite(self.tag_size) and self.tag_size >= 0.0):
            raise ValueError(f"tag_size must be >= 0 m, got {self.tag_size}")
        if not (math.isfinite(self.ambiguity_floor_px) and self.ambiguity_floor_px >= 0.0):
            raise ValueError(f"ambiguity_floor_px must be >= 0, got {self.ambiguity_floor_px}")
        if not math.isfinite(self.min_decision_margin):
            raise ValueError("min_decision_margin must be finite")

    def family_for(self, tag_map: TagMap | None) -> str:
        """The family detected with ``tag_map``: this config's, else the map's, else tagStandard41h12."""
        return self.family or (tag_map.family if tag_map is not None else DEFAULT_FAMILY)


_SEED_NAMES = {
    "decimate": "quad_decimate",
    "blur": "quad_sigma",
    "threads": "nthreads",
    "refine-edges": "refine_edges",
    "sharpening": "decode_sharpening",
}
_SEED_IGNORED = frozenset(
    {"size", "z_up", "pub_inv", "image_transport", "debug", "tag_ids", "tag_frames", "tag_sizes"}
)


def translate_seed(values: dict[str, Any], source: str) -> dict[str, Any]:
    """Map the seed apriltag_ros parameter names onto this Config's (others pass through)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key in _SEED_IGNORED:
            continue
        name = _SEED_NAMES.get(key, key)
        if name == "refine_edges" and isinstance(value, int) and not isinstance(value, bool):
            value = bool(value)
        if name == "family" and isinstance(value, str) and not value.startswith("tag"):
            value = "tag" + value  # seed: "Standard41h12" / "36h11"
        out[name] = value
    return out


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Load the detector Config from a file, TAGVIO_DETECTOR_* env and ``--set`` overrides.

    Raises:
        ConfigError: naming the file and key of a bad value.
    """
    return load_config(Config, path, overrides=overrides, env_prefix=ENV_PREFIX, translate=translate_seed)
