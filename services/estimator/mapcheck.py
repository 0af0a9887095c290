"""``tagvio map check``: which tags of a map disagree with the rest, by how much, and how.

Each accepted VisionPose of a run over a recording says where the camera was, from the tags
that agreed (the estimator's own outlier rejection, motion prior and quarantine decide
that). A tag's candidate in the same message is its own body pose T_WB,i = T_WA · T_AC · T_CB,
so where that tag really is, seen from the pose, is::

    T_WA,seen = T_WB · inv(T_WB,i) · T_WA = T_WB · T_BC · T_CA

(its position depends on the tag's measured translation only, not on the rotation that a
lone tag's IPPE ambiguity may flip). Over the run, per tag: the frames it was seen in beside
at least one other inlier tag, in how many of them it was more than ``dist_m`` from its map
position, by how much, and where it was seen instead. Verdicts:

- ``moved``: it disagrees in most frames, always at about one other place (the evidence
  names the place: the tag was moved after mapping, or the map is wrong about it);
- ``duplicate``: it fits its map position in some frames and is seen at one other place in
  others, or twice in one frame (a second print of the id);
- ``inconsistent``: it disagrees repeatedly but not at one place (a repeated misdecode, a
  tag that is not flat or not rigid);
- ``ok`` otherwise.

A tag the estimator re-learned (relearn.py: its candidate says ``re-learned at ...``) adds
to its evidence where it was seen while used at the learned place, and in how many frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from services.estimator.relearn import RELEARNED
from tagvio.geometry import invert, transform_from_pq
from tagvio.tagmap import TagMap

F64 = NDArray[np.float64]
Verdict = Literal["ok", "moved", "duplicate", "inconsistent"]


@dataclass
class TagCheck:
    """One tag's record over a run (positions in the map frame, m)."""

    id: int
    map_p: F64
    frames: int = 0  # seen beside at least one other inlier tag of an accepted pose
    twice: int = 0  # frames in which the id was seen twice
    offsets: list[float] = field(default_factory=list)  # per frame: |seen - map|
    seen: list[F64] = field(default_factory=list)  # per frame: where it was seen
    relearned: list[F64] = field(default_factory=list)  # where it was seen while used at a re-learned place
    verdict: Verdict = "ok"
    evidence: str = ""

    def disagree(self, dist_m: float) -> NDArray[np.bool_]:
        """Per frame: more than ``dist_m`` from its map position."""
        return np.asarray(self.offsets) > dist_m

    def to_dict(self, dist_m: float) -> dict[str, Any]:
        """The JSON form (``tagvio map check --json``)."""
        off = np.asarray(self.offsets)
        bad = off > dist_m
        return {
            "id": self.id,
            "frames": self.frames,
            "disagree": int(bad.sum()),
            "disagree_median_m": round(float(np.median(off[bad])), 3) if bad.any() else 0.0,
            "disagree_max_m": round(float(off[bad].max()), 3) if bad.any() else 0.0,
            "twice_in_a_frame": self.twice,
            "relearned_frames": len(self.relearned),
            "verdict": self.verdict,
            "evidence": self.evidence,
        }


def _body(msg: dict[str, Any]) -> F64:
    return transform_from_pq(np.asarray(msg["p"], dtype=np.float64), np.asarray(msg["q"], dtype=np.float64))


def record(checks: dict[int, TagCheck], vp: dict[str, Any], tag_map: TagMap) -> None:
    """Add one VisionPose's candidates to ``checks`` (an invalid pose adds nothing)."""
    if not vp.get("valid"):
        return
    T_WB = _body(vp)
    n_used = int(vp.get("n_used", 0))
    cands = [c for c in vp.get("candidates") or [] if c["id"] in tag_map.tags]
    counts: dict[int, int] = {}
    for c in cands:
        counts[c["id"]] = counts.get(c["id"], 0) + 1
    for c in cands:
        if n_used - (1 if c.get("inlier") else 0) < 1:
            continue  # the pose is this tag's own: nothing else to compare it with
        tid = int(c["id"])
        T_WA = np.asarray(tag_map.tags[tid].T_WA, dtype=np.float64)
        chk = checks.setdefault(tid, TagCheck(tid, T_WA[:3, 3].copy()))
        seen = (T_WB @ invert(_body(c)) @ T_WA)[:3, 3]
        chk.frames += 1
        chk.offsets.append(float(np.linalg.norm(seen - chk.map_p)))
        chk.seen.append(seen)
        if c.get("inlier") and str(c.get("reason", "")).startswith(RELEARNED):
            chk.relearned.append(seen)
    for tid, n in counts.items():
        if n > 1 and tid in checks:
            checks[tid].twice += 1


def judge(chk: TagCheck, *, dist_m: float, min_frames: int) -> None:
    """Set the verdict and evidence of one tag (module docstring)."""
    bad = chk.disagree(dist_m)
    n_bad, n_ok = int(bad.sum()), int((~bad).sum())
    if n_bad < min_frames and chk.twice == 0:
        chk.verdict, chk.evidence = "ok", ""
        return
    where = np.median(np.asarray(chk.seen)[bad], axis=0) if n_bad else chk.map_p
    spread = float(np.median(np.linalg.norm(np.asarray(chk.seen)[bad] - where, axis=1))) if n_bad else 0.0
    off = float(np.median(np.asarray(chk.offsets)[bad])) if n_bad else 0.0
    at = f"at [{where[0]:.2f}, {where[1]:.2f}, {where[2]:.2f}] (map: [{chk.map_p[0]:.2f}, {chk.map_p[1]:.2f}, {chk.map_p[2]:.2f}])"
    if n_bad >= min_frames and spread > dist_m:
        chk.verdict = "inconsistent"
        chk.evidence = (
            f"off its map position in {n_bad} of {chk.frames} frames by {off:.2f} m (median), "
            f"not at one place (spread {spread:.2f} m): misdecoded again and again, or not rigid"
        )
    elif chk.twice or (n_ok >= min_frames and n_bad >= min_frames):
        chk.verdict = "duplicate"
        chk.evidence = (
            f"fits its map position in {n_ok} of {chk.frames} frames and is seen {off:.2f} m away {at} "
            f"in {n_bad}" + (f"; seen twice in one frame {chk.twice} times" if chk.twice else "")
        )
    else:
        chk.verdict = "moved"
        chk.evidence = f"seen {off:.2f} m from its map position in {n_bad} of {chk.frames} frames, {at}"
    if chk.relearned:
        p = np.median(np.asarray(chk.relearned), axis=0)
        chk.evidence += (
            f"; re-learned by the estimator at [{p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}] and used there in "
            f"{len(chk.relearned)} frames"
        )


def check_map(
    poses: Iterable[dict[str, Any]], tag_map: TagMap, *, dist_m: float = 0.25, min_frames: int = 3
) -> list[TagCheck]:
    """Every tag seen beside another in ``poses`` (VisionPose dicts of one run), judged; by id."""
    checks: dict[int, TagCheck] = {}
    for vp in poses:
        record(checks, vp, tag_map)
    out = [checks[k] for k in sorted(checks)]
    for chk in out:
        judge(chk, dist_m=dist_m, min_frames=min_frames)
    return out
