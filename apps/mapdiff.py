"""Per-tag differences between two maps (``tagvio map diff A B``) and the picture of them.

The same table and picture serve ``tagvio map refine`` (nominal -> refined): each tag's
shift (B - A, map axes, mm), its rotation (deg), and a top view of the map with every tag
coloured by how far it moved and an arrow, exaggerated, showing where to.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tagvio.geometry import rotation_angle
from tagvio.mapsheets import Sheet
from tagvio.tagmap import TagMap


def gauge(a: TagMap, b: TagMap, ids: Iterable[int] | None = None) -> np.ndarray:
    """The rigid T (4, 4) that best maps B's tag centres onto A's (Kabsch, over ``ids`` or all common).

    Images fix a map only up to such a transform (the gauge); a refined map's frame comes
    from its prior, so comparing it with another map's frame is a separate question.
    """
    common = sorted(set(a.tags) & set(b.tags) if ids is None else set(ids) & set(a.tags) & set(b.tags))
    T = np.eye(4)
    if len(common) < 3:
        return T
    P = np.array([b.tags[t].position for t in common])
    Q = np.array([a.tags[t].position for t in common])
    pc, qc = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((Q - qc).T @ (P - pc))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T[:3, :3] = U @ D @ Vt
    T[:3, 3] = qc - T[:3, :3] @ pc
    return T


def diff_rows(a: TagMap, b: TagMap, T_ab: np.ndarray | None = None) -> list[dict[str, Any]]:
    """One row per tag in both maps: id, dx/dy/dz/d (mm, B - A in map axes), rot_deg.

    ``T_ab``: apply this to B first (e.g. :func:`gauge`).
    """
    rows = []
    T = np.eye(4) if T_ab is None else T_ab
    for tid in sorted(set(a.tags) & set(b.tags)):
        ta, tb_pose = a.tags[tid], T @ b.tags[tid].T_WA
        d = (tb_pose[:3, 3] - ta.position) * 1e3
        rows.append(
            {
                "id": tid,
                "dx_mm": float(d[0]),
                "dy_mm": float(d[1]),
                "dz_mm": float(d[2]),
                "d_mm": float(np.linalg.norm(d)),
                "rot_deg": math.degrees(rotation_angle(ta.T_WA[:3, :3], tb_pose[:3, :3])),
            }
        )
    return rows


def summary(rows: list[dict[str, Any]], a: TagMap, b: TagMap) -> dict[str, Any]:
    """Counts, RMS and maximum of the differences."""
    d = np.array([r["d_mm"] for r in rows]) if rows else np.zeros(0)
    rot = np.array([r["rot_deg"] for r in rows]) if rows else np.zeros(0)
    return {
        "common": len(rows),
        "only_a": len(set(a.tags) - set(b.tags)),
        "only_b": len(set(b.tags) - set(a.tags)),
        "rms_mm": float(np.sqrt(np.mean(d**2))) if len(d) else 0.0,
        "max_mm": float(d.max()) if len(d) else 0.0,
        "rms_deg": float(np.sqrt(np.mean(rot**2))) if len(rot) else 0.0,
        "max_deg": float(rot.max()) if len(rot) else 0.0,
    }


def format_table(rows: Iterable[dict[str, Any]], extra: Mapping[int, str] | None = None) -> str:
    """A fixed-width text table of diff rows (``extra``: a note per id, e.g. "moved")."""
    lines = [f"{'id':>6} {'dx mm':>8} {'dy mm':>8} {'dz mm':>8} {'|d| mm':>8} {'rot deg':>8}  note"]
    for r in rows:
        note = (extra or {}).get(r["id"], "")
        lines.append(
            f"{r['id']:>6} {r['dx_mm']:8.3f} {r['dy_mm']:8.3f} {r['dz_mm']:8.3f} {r['d_mm']:8.3f} "
            f"{r['rot_deg']:8.4f}  {note}".rstrip()
        )
    return "\n".join(lines)


def plot_diff(
    a: TagMap,
    b: TagMap,
    out: Path,
    *,
    title: str,
    sheets: Iterable[Sheet] = (),
    named: Mapping[int, str] | None = None,
) -> None:
    """Top view (x right, y down as the map is seen from above) of A's tags coloured by |B - A|.

    Arrows show B - A, scaled so that the largest is 6 % of the map's extent (the scale is in
    the title); sheets are outlined; ``named`` tags are circled and labelled. A map that is
    not on the floor is drawn on the two axes its tags spread over most.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = diff_rows(a, b)
    ids = [r["id"] for r in rows]
    P3 = np.array([a.tags[i].position for i in ids]).reshape(-1, 3)
    # floor maps: x, y; a wall (TagSLAM's recordings): the two axes the tags spread over
    ax2 = [0, 1] if len(P3) < 2 else sorted(np.argsort(-np.ptp(P3, axis=0))[:2].tolist())
    P = P3[:, ax2]
    D = np.array([[r["dx_mm"], r["dy_mm"], r["dz_mm"]] for r in rows]).reshape(-1, 3)[:, ax2] * 1e-3
    mag = np.array([r["d_mm"] for r in rows])
    ext = float(np.ptp(P, axis=0).max()) if len(P) > 1 else 1.0
    big = float(np.abs(D).max()) if len(D) else 0.0
    gain = 0.06 * ext / big if big > 1e-6 else 0.0
    fig, ax = plt.subplots(figsize=(10, 10 * max(0.4, min(2.0, _aspect(P)))))
    for s in sheets:
        ax.add_patch(plt.Rectangle(s.origin, *s.size, fill=False, lw=0.6, ec="0.6"))
        ax.text(s.origin[0] + 0.005, s.origin[1] + 0.02, s.name, fontsize=6, color="0.5")
    sc = ax.scatter(P[:, 0], P[:, 1], c=mag, cmap="viridis", s=18, zorder=3)
    ax.quiver(
        P[:, 0], P[:, 1], D[:, 0] * gain, D[:, 1] * gain, angles="xy", scale_units="xy", scale=1, width=0.002
    )
    for tid, label in (named or {}).items():
        if tid in a.tags:
            x, y = a.tags[tid].position[ax2]
            ax.scatter([x], [y], s=160, facecolors="none", edgecolors="red", zorder=4)
            ax.annotate(
                f"{tid} {label}", (x, y), xytext=(6, 6), textcoords="offset points", color="red", fontsize=8
            )
    fig.colorbar(sc, ax=ax, label="|shift| (mm)", shrink=0.7)
    if len(P):  # a line of tags still gets a readable strip around it
        lo, hi = P.min(axis=0), P.max(axis=0)
        pad = np.maximum(0.05 * ext, (0.3 * ext - (hi - lo)) / 2)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel(f"map {'xyz'[ax2[0]]} (m)")
    ax.set_ylabel(f"map {'xyz'[ax2[1]]} (m)")
    ax.set_title(f"{title}\narrows x{gain:.0f}" if gain else f"{title}\n(no shift above 1 um)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _aspect(P: np.ndarray) -> float:
    if len(P) < 2:
        return 1.0
    w, h = np.ptp(P, axis=0)
    return float(h / w) if w > 0 else 1.0


def vo_rmse_in_frame(recording: Path, T: np.ndarray) -> dict[str, float | None]:
    """VO position RMSE (m) of a recorded flight with the truth first moved by T (4, 4).

    A map refined from images lives in the frame its prior gives it; ``T = gauge(refined,
    true)`` moves the simulator's truth into that frame, so the remaining error is what the
    map's shape costs the estimate (``analysis.analyse`` on the moved truth).
    """
    import dataclasses

    from apps import analysis

    data = analysis.FlightData.from_messages(analysis.load_recording(recording))
    moved = dataclasses.replace(data, truth_p=data.truth_p @ T[:3, :3].T + T[:3, 3])
    m = analysis.analyse(moved)
    return {"rmse_m": m["vo"]["rmse_m"], "max_m": m["vo"]["max_m"]}
