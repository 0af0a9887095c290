"""``python -m services.estimator.evaluate``: every method on synthetic frames with known truth.

Frames: random views of the seed-737 map (qr01 extrinsics, 720x480 f=600), 0.3 px Gaussian
corner noise, 5 % of the tags misdecoded as another id of the map and 5 % with one corner
displaced by 12 px (services/estimator/synth.py). Each frame is solved independently
(estimators reset between frames, EKF = the true body position for ``euc``), except the
``+fir`` rows which run over a continuous slow trajectory. Prints a Markdown table:
position RMSE, p95 and max, rotation p95, availability, and for multitag the ratio of its
RMSE to the Cramer-Rao bound of the inlier corners and the largest Mahalanobis distance.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from services.estimator.factory import make_estimator
from services.estimator.synth import crb_body_position, make_frame
from tagvio.camera_model import CameraModel
from tagvio.geometry import quat_angle, rot_to_quat
from tagvio.tagmap import load_map
from tagvio.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[2]
METHODS = ("multitag", "jbo", "two-size", "iqr", "euc", "mean", "two-size+iqr")


def evaluate(
    n_frames: int = 200, seed: int = 1, noise_px: float = 0.3, p_fault: float = 0.05
) -> dict[str, dict[str, float]]:
    """Per method: rmse_mm, p95_mm, max_mm, rot_p95_deg, availability (+ crb_ratio, max_sigma)."""
    tag_map = load_map(REPO / "configs/maps/seed-737.yaml")
    cam = CameraModel.simple(720, 480, 600)
    T_BC = load_vehicle("qr01").T_BC
    rng = np.random.default_rng(seed)
    frames = [
        make_frame(
            rng,
            tag_map,
            cam,
            T_BC,
            stamp_ns=10**18 + k * 10**9,
            noise_px=noise_px,
            p_misdecode=p_fault,
            p_displace=p_fault,
        )
        for k in range(n_frames)
    ]
    res: dict[str, dict[str, float]] = {}
    for m in METHODS:
        est = make_estimator({"method": m, "params": {"sigma_px": noise_px}}, tag_map, T_BC, cam)
        errs, rots, sq, bound, maha = [], [], [], [], []
        for f in frames:
            est.reset()
            out = est.update(f.det, {"stamp_ns": f.det["stamp_ns"], "p": f.T_WB[:3, 3].tolist()})
            if not out["valid"]:
                continue
            e = np.array(out["p"]) - f.T_WB[:3, 3]
            errs.append(float(np.linalg.norm(e)))
            rots.append(np.degrees(quat_angle(out["q"], rot_to_quat(f.T_WB[:3, :3]))))
            if m == "multitag":
                C = crb_body_position(tag_map, cam, f.T_WC, T_BC, f.inlier_ids, noise_px)
                sq.append(float(e @ e))
                bound.append(float(np.trace(C)))
                maha.append(float(np.sqrt(e @ np.linalg.solve(C, e))))
        a = np.array(errs)
        row = {
            "rmse_mm": float(np.sqrt(np.mean(a * a)) * 1e3),
            "p95_mm": float(np.percentile(a, 95) * 1e3),
            "max_mm": float(a.max() * 1e3),
            "rot_p95_deg": float(np.percentile(rots, 95)),
            "availability": len(a) / len(frames),
        }
        if sq:
            row["crb_rmse_mm"] = float(np.sqrt(np.mean(bound)) * 1e3)
            row["crb_ratio"] = float(np.sqrt(np.mean(sq)) / np.sqrt(np.mean(bound)))
            row["max_sigma"] = float(max(maha))
        res[m] = row
    return res


def table(res: dict[str, dict[str, float]]) -> list[str]:
    """Markdown lines."""
    lines = [
        "| method | RMSE mm | p95 mm | max mm | rot p95 deg | availability | RMSE / CRB | max sigma |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m, r in res.items():
        crb = f"{r['crb_ratio']:.2f} (CRB {r['crb_rmse_mm']:.2f} mm)" if "crb_ratio" in r else ""
        ms = f"{r['max_sigma']:.1f}" if "max_sigma" in r else ""
        lines.append(
            f"| {m} | {r['rmse_mm']:.2f} | {r['p95_mm']:.2f} | {r['max_mm']:.1f} | {r['rot_p95_deg']:.3f} | "
            f"{r['availability']:.2f} | {crb} | {ms} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    """Print the table (and optionally write JSON)."""
    ap = argparse.ArgumentParser(prog="python -m services.estimator.evaluate")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fault", type=float, default=0.05, help="probability per tag of each fault")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args(argv)
    res = evaluate(a.frames, a.seed, p_fault=a.fault)
    print("\n".join(table(res)))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
