"""The jump gate: whether a new body pose continues the track, restarts it, or must wait.

EKF2 treats a change of ``reset_counter`` as "the vision frame was reset": it resets its
vision fusion to the new pose instead of gating it. So a wrong pose published with a new
``reset_counter`` (one misdecoded tag seen alone, a flipped lone-tag solution) would yank the
autopilot's position by metres. A drone cannot move 0.3 m between two frames 33 ms apart,
so within ``max_age_s`` of the last accepted pose a jump is held back until
``confirm`` consecutive frames agree on it (each within the gate of the one before);
a frame that agrees with the track again drops the held jump (counted ``jump_rejected``).
A held frame publishes no pose (flag ``jump_held``). After ``max_age_s`` without an
accepted pose the next one re-initialises the track at once (there is nothing left to
contradict it), which also bounds how long a true jump can be held.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from services.estimator.config import Params
from tagvio.geometry import quat_angle

F64 = NDArray[np.float64]
Verdict = Literal["track", "reset", "held"]


@dataclass
class JumpGate:
    """One track's gate; ``reset_counter`` is what the VisionPoses carry."""

    gate_m: float
    gate_rad: float
    max_age_s: float
    confirm: int
    reset_counter: int = 0
    rejected: int = 0
    _last: tuple[int, F64, F64] | None = None
    _pending: list[tuple[int, F64, F64]] = field(default_factory=list)
    _had_pose: bool = False

    def forget(self) -> None:
        """Drop the track (an explicit estimator reset): the next pose re-initialises it."""
        self._last = None
        self._pending.clear()

    def _apart(self, a: tuple[int, F64, F64], p: F64, q: F64) -> bool:
        dp = float(np.linalg.norm(p - a[1]))
        dr = quat_angle(q, a[2])
        return (self.gate_m > 0 and dp > self.gate_m) or (self.gate_rad > 0 and dr > self.gate_rad)

    def check(self, stamp_ns: int, p: F64, q: F64) -> Verdict:
        """Judge the pose (p, q [w, x, y, z]) of ``stamp_ns``; "track" and "reset" accept it."""
        pose = (stamp_ns, np.array(p, dtype=np.float64), np.array(q, dtype=np.float64))
        last = self._last
        if last is None or not 0 <= stamp_ns - last[0] <= self.max_age_s * 1e9:
            return self._accept(pose, reset=self._had_pose)
        if not self._apart(last, pose[1], pose[2]):
            if self._pending:
                self.rejected += 1
                self._pending.clear()
            return self._accept(pose, reset=False)
        if self._pending and not self._apart(self._pending[-1], pose[1], pose[2]):
            self._pending.append(pose)
        else:
            self._pending = [pose]
        if len(self._pending) >= self.confirm:
            return self._accept(pose, reset=True)
        return "held"

    def _accept(self, pose: tuple[int, F64, F64], *, reset: bool) -> Verdict:
        self._last = pose
        self._pending.clear()
        self._had_pose = True
        if reset:
            self.reset_counter += 1
            return "reset"
        return "track"


def jump_gate(params: Params) -> JumpGate:
    """The gate configured by an estimator's params (jump_gate_*, prior_max_age_s, jump_confirm_frames)."""
    return JumpGate(
        params.jump_gate_m, params.jump_gate_rad, params.prior_max_age_s, params.jump_confirm_frames
    )
