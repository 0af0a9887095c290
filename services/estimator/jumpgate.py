"""The jump gate: whether a new body pose continues the track, restarts it, or must wait.

EKF2 treats a change of ``reset_counter`` as "the vision frame was reset": it resets its
vision fusion to the new pose instead of gating it. So a wrong pose published with a new
``reset_counter`` (one misdecoded tag seen alone, a flipped lone-tag solution, a tag that is
not where the map says) would yank the autopilot's position by metres. A drone cannot move
0.3 m between two frames 33 ms apart, so within ``max_age_s`` of the last accepted pose a
pose far from the motion prior is a jump:

- the motion prior (:meth:`JumpGate.prior`) is the last accepted pose, that pose
  extrapolated to the frame's stamp with the velocity of the last two, and the autopilot's
  odometry extrapolated likewise when it is fresh and agreed with the last accepted pose (so
  an EKF that has not yet fused vision is never trusted); a pose within the gate of any of
  them is no jump (so a pose the plain last-pose gate accepts is never held);
- after ``max_age_s`` without an accepted pose the trusted EKF alone stays the prior, up to
  ``ekf_max_age_s`` after that pose (the autopilot dead-reckons meanwhile);
- a jump seen on fewer than ``min_tags`` inlier tags is held and never confirms while the
  track lives (one or two tags that disagree with the prior cannot move the drone: a moved,
  duplicated or misdecoded tag looks exactly like that);
- a jump on ``min_tags`` or more tags is held until ``confirm`` consecutive such frames
  agree on it (each within the gate of the one before); a frame that agrees with the prior
  again drops the held jump (counted ``jump_rejected``).

A held frame publishes no pose (flag ``jump_held``). After ``max_age_s`` without an
accepted pose (and ``ekf_max_age_s`` with a trusted EKF) there is no prior: a pose on
``min_tags`` or more tags (re-)initialises the track at once, which also bounds how long a
true jump can be held. With fewer tags and no prior (start-up, or after a gap) nothing says
whether the one or two tags in view are where the map says, and a wrong first pose would
initialise the autopilot metres off; so such a pose needs consensus (:meth:`JumpGate._start`):
over consecutive frames that agree on it (each within the gate of the one before, within
``max_age_s``), the distinct tags behind it must outnumber the tags in view that contradict
it (``against``: all corners off the pose), and be two or more, or the same tags must have
been seen on ``confirm`` frames. A drone on the ground seeing one tag waits one frame; a
lone tag contradicted by another tag waits until more tags agree (held, ``"consensus"``).
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from services.estimator.config import Params
from tagvio.geometry import quat_angle

F64 = NDArray[np.float64]
Verdict = Literal["track", "reset", "held", "consensus"]
Pose = tuple[int, F64, F64]  # (stamp_ns, p, q [w, x, y, z])


@dataclass(frozen=True)
class Prior:
    """Where the body is expected at a frame: ``poses`` (any of them will do) and their source."""

    poses: tuple[Pose, ...]
    source: Literal["ekf", "track"]


@dataclass
class JumpGate:
    """One track's gate; ``reset_counter`` is what the VisionPoses carry."""

    gate_m: float
    gate_rad: float
    max_age_s: float
    confirm: int
    min_tags: int = 1
    ekf_max_age_s: float = 0.0  # how long after the last accepted pose a trusted EKF alone is the prior
    reset_counter: int = 0
    rejected: int = 0
    _last: Pose | None = None
    _vel: F64 | None = None  # m/s, from the last two accepted poses of the track
    _ekf_ok: bool = False  # the autopilot's odometry agreed with the last accepted pose
    _pending: list[Pose] = field(default_factory=list)
    _start_poses: list[Pose] = field(default_factory=list)  # held without a prior (consensus)
    _support: set[int] = field(default_factory=set)  # the tags behind them
    _against: set[int] = field(default_factory=set)  # tags in view that contradicted them
    _had_pose: bool = False
    started: bool = False  # check()'s last pose had no prior (accepted: it began a track)

    @property
    def enabled(self) -> bool:
        """False when both gates are 0 (every pose is accepted, nothing is a jump)."""
        return self.gate_m > 0 or self.gate_rad > 0

    def forget(self) -> None:
        """Drop the track (an explicit estimator reset): the next pose re-initialises it."""
        self._last = None
        self._vel = None
        self._ekf_ok = False
        self._pending.clear()
        self._start_poses.clear()

    def apart(self, a: Pose, p: F64, q: F64) -> bool:
        """Whether (p, q) is beyond the gate from pose ``a`` (plain floats: 3- and 4-vectors)."""
        if self.gate_m > 0 and math.dist(p.tolist(), a[1].tolist()) > self.gate_m:
            return True
        return self.gate_rad > 0 and quat_angle(q, a[2]) > self.gate_rad

    def far(self, prior: Prior, p: F64, q: F64) -> bool:
        """Whether (p, q) is beyond the gate from every pose of the prior."""
        return all(self.apart(a, p, q) for a in prior.poses)

    def _alive(self, stamp_ns: int, age_s: float) -> bool:
        return self._last is not None and 0 <= stamp_ns - self._last[0] <= age_s * 1e9

    def prior(self, stamp_ns: int, ekf: dict[str, Any] | None = None) -> Prior | None:
        """The motion prior at ``stamp_ns`` (module docstring), or None without a live track.

        Beyond ``max_age_s`` after the last accepted pose only a trusted, fresh EKF is one, up
        to ``ekf_max_age_s`` (the autopilot dead-reckons meanwhile; a lone wrong tag seen for a
        while then still cannot move the drone).
        """
        last = self._last
        if last is None:
            return None
        if not self._alive(stamp_ns, self.max_age_s):
            e = (
                self._ekf_at(ekf, stamp_ns)
                if self._ekf_ok and self._alive(stamp_ns, self.ekf_max_age_s)
                else None
            )
            return None if e is None else Prior((e,), "ekf")
        poses = [last]
        if self._vel is not None:
            poses.append((stamp_ns, last[1] + self._vel * ((stamp_ns - last[0]) * 1e-9), last[2]))
        e = self._ekf_at(ekf, stamp_ns) if self._ekf_ok else None
        if e is not None:
            return Prior((e, *poses), "ekf")
        return Prior(tuple(poses), "track")

    def _ekf_at(self, ekf: dict[str, Any] | None, stamp_ns: int) -> Pose | None:
        """The odometry extrapolated to ``stamp_ns`` with its velocity, if within max_age_s."""
        if ekf is None:
            return None
        dt = (stamp_ns - int(ekf.get("stamp_ns", 0))) * 1e-9
        if abs(dt) > self.max_age_s:
            return None
        p = [float(x) for x in ekf["p"]]
        v = [float(x) for x in ekf.get("v") or (0.0, 0.0, 0.0)]
        if all(map(math.isfinite, v)):
            p = [pi + vi * dt for pi, vi in zip(p, v, strict=True)]
        q = [float(x) for x in ekf["q"]]
        if not (all(map(math.isfinite, p)) and all(map(math.isfinite, q))):
            return None
        return (stamp_ns, np.array(p), np.array(q))

    def check(
        self,
        stamp_ns: int,
        p: F64,
        q: F64,
        *,
        tags: Collection[int] | None = None,
        against: Collection[int] = (),
        ekf: dict[str, Any] | None = None,
    ) -> Verdict:
        """Judge the pose (p, q [w, x, y, z]) of ``stamp_ns``; "track" and "reset" accept it.

        ``tags``: ids of the inlier tags behind the pose (None: not counted, no min_tags
        rule and no consensus); ``against``: ids of tags in view that contradict it;
        ``ekf``: the latest Odometry/1, for the motion prior. "held" and "consensus"
        (no prior, too few tags agree yet) publish nothing.
        """
        pose = (stamp_ns, np.array(p, dtype=np.float64), np.array(q, dtype=np.float64))
        ref = self.prior(stamp_ns, ekf)
        n_tags = None if tags is None else len(tags)
        self.started = ref is None
        if ref is None:
            if n_tags is None or n_tags >= self.min_tags or not self.enabled:
                return self._accept(pose, ekf, reset=self._had_pose)
            return self._start(pose, set(tags or ()), set(against), ekf)
        if not self.far(ref, pose[1], pose[2]):
            if self._pending:
                self.rejected += 1
                self._pending.clear()
            return self._accept(pose, ekf, reset=not self._alive(stamp_ns, self.max_age_s))
        if n_tags is not None and n_tags < self.min_tags:
            return "held"
        if self._pending and not self.apart(self._pending[-1], pose[1], pose[2]):
            self._pending.append(pose)
        else:
            self._pending = [pose]
        if len(self._pending) >= self.confirm:
            return self._accept(pose, ekf, reset=True)
        return "held"

    def _start(self, pose: Pose, tags: set[int], against: set[int], ekf: dict[str, Any] | None) -> Verdict:
        """No prior and fewer than min_tags tags: accept on consensus (module docstring), else hold."""
        held = self._start_poses
        last = held[-1] if held else None
        if (
            last is not None
            and 0 <= pose[0] - last[0] <= self.max_age_s * 1e9
            and not self.apart(last, *pose[1:])
        ):
            held.append(pose)
            self._support |= tags
            self._against |= against
        else:
            self._start_poses = [pose]
            self._support, self._against = set(tags), set(against)
        support = self._support - self._against  # (a tag on both sides is no support)
        if len(support) > len(self._against) and (
            len(support) >= 2 or len(self._start_poses) >= self.confirm
        ):
            return self._accept(pose, ekf, reset=self._had_pose)
        return "consensus"

    def _accept(self, pose: Pose, ekf: dict[str, Any] | None, *, reset: bool) -> Verdict:
        last = self._last
        dt = 0.0 if last is None else (pose[0] - last[0]) * 1e-9
        if reset or last is None:
            self._vel = None
        elif dt >= 0.005:  # (closer stamps would turn pose noise into a wild velocity)
            self._vel = (pose[1] - last[1]) / dt
        e = self._ekf_at(ekf, pose[0])
        self._ekf_ok = e is not None and not self.apart(e, pose[1], pose[2])
        self._last = pose
        self._pending.clear()
        self._start_poses.clear()
        self._had_pose = True
        if reset:
            self.reset_counter += 1
            return "reset"
        return "track"


def jump_gate(params: Params) -> JumpGate:
    """The gate configured by an estimator's params (jump_gate_*, prior_max_age_s, jump_*)."""
    return JumpGate(
        params.jump_gate_m,
        params.jump_gate_rad,
        params.prior_max_age_s,
        params.jump_confirm_frames,
        min_tags=params.jump_min_tags,
        ekf_max_age_s=params.prior_ekf_max_age_s,
    )
