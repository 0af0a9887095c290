"""``tagvio render``: write the frame a camera at a pose sees of a tag map (a PNG).

Example::

    tagvio render --map configs/maps/seed-737.yaml --camera qr01-picam
                  --pose 2.45,1.72,-1.0,1,0,0,0 --out frame.png --noise 2   (one line)

``--pose`` is T_WC: the camera position in the map frame (m) and its rotation [w, x, y, z]
(camera frame = OpenCV optical). In the z-down seed maps a camera 1 m above the floor
looking straight down with its x along the map x is ``X,Y,-1,1,0,0,0``. ``--camera`` is
a camera_info YAML path or a name in configs/cameras/ (``default``, ``qr01-picam``,
``hr01-d435``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from tagvio.camera_model import CameraModel, load_camera
from tagvio.errors import TagvioError
from tagvio.geometry import transform_from_pq
from tagvio.render import Effects, Renderer
from tagvio.tagmap import load_map

CAMERA_DIR = Path(__file__).resolve().parent.parent / "configs" / "cameras"


def resolve_camera(name_or_path: str) -> CameraModel:
    """A camera from a file path or a name of configs/cameras/ (without .yaml)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return load_camera(p)
    candidate = CAMERA_DIR / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = ", ".join(sorted(f.stem for f in CAMERA_DIR.glob("*.yaml")))
        raise TagvioError(f"unknown camera {name_or_path!r}; known: {known}, or give a file path")
    return load_camera(candidate)


def _floats(text: str, n: int, what: str) -> np.ndarray:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError as err:
        raise TagvioError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from err
    if len(vals) != n or not all(np.isfinite(vals)):
        raise TagvioError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return np.array(vals)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tagvio render", description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", required=True, help="tag map (native or seed YAML)")
    ap.add_argument("--camera", default="default", help="camera_info YAML or a configs/cameras name")
    ap.add_argument("--pose", required=True, help="T_WC as x,y,z,qw,qx,qy,qz (map frame, m)")
    ap.add_argument("--out", required=True, help="output image (PNG)")
    ap.add_argument(
        "--noise", dest="noise_sigma", type=float, default=0.0, help="Gaussian read noise sigma, DN"
    )
    ap.add_argument("--shot-noise", type=float, default=0.0, help="shot-noise variance per DN")
    ap.add_argument("--vignetting", type=float, default=0.0, help="corner darkening, 0..1")
    ap.add_argument("--gain-jitter", type=float, default=0.0, help="per-frame gain sigma")
    ap.add_argument(
        "--exposure", dest="exposure_s", type=float, default=0.0, help="exposure time for motion blur, s"
    )
    ap.add_argument(
        "--rolling-shutter", dest="rolling_shutter_s", type=float, default=0.0, help="readout time, s"
    )
    ap.add_argument("--velocity", default="0,0,0", help="camera velocity in the map frame vx,vy,vz (m/s)")
    ap.add_argument("--omega", default="0,0,0", help="camera angular rate in the camera frame (rad/s)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed")
    return ap


def main(argv: Sequence[str]) -> int:
    """Render one frame; 0 on success, 1 on bad input (a one-line error on stderr)."""
    a = _parser().parse_args(list(argv))
    try:
        pose = _floats(a.pose, 7, "--pose")
        q = pose[3:]
        if np.linalg.norm(q) < 1e-9:
            raise TagvioError("--pose: the quaternion must not be zero")
        T_WC = transform_from_pq(pose[:3], q / np.linalg.norm(q))
        v_W = _floats(a.velocity, 3, "--velocity")
        w_C = _floats(a.omega, 3, "--omega")
        try:
            effects = Effects.from_settings(a)
        except ValueError as err:
            raise TagvioError(str(err)) from err
        tag_map = load_map(a.map)
        camera = resolve_camera(a.camera)
        img = Renderer(tag_map, camera, effects, seed=a.seed).render(T_WC, v_W=v_W, w_C=w_C)
        out = Path(a.out)
        if out.parent and not out.parent.exists():
            raise TagvioError(f"--out: folder {out.parent} does not exist")
        if not cv2.imwrite(str(out), img):
            raise TagvioError(f"--out: cannot write {out} (use a .png or .jpg name)")
    except TagvioError as err:
        print(f"tagvio render: {err}", file=sys.stderr)
        return 1
    print(f"wrote {out}: {camera.width}x{camera.height} from {a.map}")
    return 0
