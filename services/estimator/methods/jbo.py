"""``jbo`` (just_bigger_one): only the largest tag, lowest id among equals (thesis 3.6.1).

The original relied on the detector's id sorting (lowest id = biggest class, 6.2); here the
choice is explicit: largest map size first, then the lowest id; ids not in the map never
reach this filter (V4 dropped the whole frame when the lowest id was unknown).
"""

from __future__ import annotations

from services.estimator.config import Params
from services.estimator.core import Candidate
from services.estimator.thesis import FilterContext, active

NAME = "jbo"


class JboFilter:
    """Keep one candidate: max size, then min id."""

    name = NAME

    def __init__(self, params: Params) -> None:
        self.params = params

    def apply(self, cands: list[Candidate], ctx: FilterContext) -> None:
        """Reject all but the largest, lowest-id tag."""
        act = active(cands)
        if not act:
            return
        best = min(act, key=lambda c: (-c.size, c.id))
        for c in act:
            if c is not best:
                c.inlier = False
                c.reason = f"jbo: not the largest tag (kept {best.id})"


FILTER = JboFilter
