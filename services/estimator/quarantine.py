"""Per-tag consistency over time: a tag that keeps disagreeing with the others is quarantined.

A tag whose four corners all miss the pose the other tags agree on is not noise: the map is
wrong about it (the tag was moved after mapping, a second print of the id hangs elsewhere,
or the id is misdecoded again and again). One such frame is handled by the joint solve's
rejection; but if the same tag is later seen alone, or with one other tag, it can win and
move the drone. So each accepted pose judges every tag in view (:meth:`TagConsistency.judge`):
``after`` consecutive frames in which a tag disagrees quarantine it (it is left out of the
solve, its candidate says why), and ``release`` consecutive frames in which it fits the pose
solved without it bring it back. Pure state, no clocks: the caller feeds it verdicts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

QUARANTINED = (
    "multitag: quarantined (its corners missed the pose of the other tags in {n} frames in a row: "
    "moved, duplicated or misdecoded); rejoins after {m} frames that fit"
)


@dataclass
class TagConsistency:
    """Consecutive disagreements per tag id and the quarantined set (after = 0: disabled)."""

    after: int
    release: int
    quarantined: set[int] = field(default_factory=set)
    _run: dict[int, int] = field(default_factory=dict)  # consecutive disagreements | agreements (quarantined)

    def reset(self) -> None:
        """Forget everything (an explicit estimator reset)."""
        self.quarantined.clear()
        self._run.clear()

    def reason(self) -> str:
        """The candidate reason of a quarantined tag."""
        return QUARANTINED.format(n=self.after, m=self.release)

    def readmit(self, tid: int) -> None:
        """Take tag ``tid`` out of quarantine at once (its place was re-learned, relearn.py)."""
        self.quarantined.discard(tid)
        self._run[tid] = 0

    def judge(self, verdicts: dict[int, bool]) -> list[str]:
        """Record one accepted frame's verdicts (tag id -> agrees); returns log lines of changes.

        A tag not in ``verdicts`` (not seen, or neither clearly in nor out, e.g. one corner
        occluded) keeps its run.
        """
        if self.after <= 0:
            return []
        if not self.quarantined and all(verdicts.values()):  # the usual frame: every run back to 0
            self._run.update(dict.fromkeys(verdicts, 0))
            return []
        events = []
        for tid, agrees in verdicts.items():
            if tid in self.quarantined:
                n = self._run.get(tid, 0) + 1 if agrees else 0
                if n >= self.release:
                    self.quarantined.discard(tid)
                    n = 0
                    events.append(
                        f"tag {tid} rejoins: it fit the pose of the other tags in {self.release} frames"
                    )
            else:
                n = 0 if agrees else self._run.get(tid, 0) + 1
                if n >= self.after:
                    self.quarantined.add(tid)
                    n = 0
                    events.append(
                        f"tag {tid} quarantined: its corners missed the pose of the other tags in {self.after} "
                        "frames in a row (moved after mapping, a duplicate id elsewhere, or misdecoded)"
                    )
            self._run[tid] = n
        return events
