"""``two-size`` (just_two_size): keep the two largest size classes present (thesis 3.6.3).

Thesis: "the markers of the two largest size classes among those identified". The
original code kept weights >= sqrt(weight of the biggest), which with M as the biggest
class kept only M (S dropped, ORIGINAL-CODE.md 6.3), and V4's limit_to_big_sizes took the
next class down even when it was empty (6.4). Here the classes are the distinct sizes
actually present; ``two_size_classes`` (V4 limit_to_big_sizes 1 or 2) says how many.
"""

from __future__ import annotations

from services.estimator.config import Params
from services.estimator.core import Candidate, size_class_index
from services.estimator.thesis import FilterContext, active

NAME = "two-size"


class TwoSizeFilter:
    """Reject tags smaller than the n largest size classes present."""

    name = NAME

    def __init__(self, params: Params) -> None:
        self.params = params

    def apply(self, cands: list[Candidate], ctx: FilterContext) -> None:
        """Keep the ``two_size_classes`` largest classes."""
        act = active(cands)
        classes = sorted({size_class_index(c.size) for c in act}, reverse=True)
        keep = set(classes[: self.params.two_size_classes])
        for c in act:
            if size_class_index(c.size) not in keep:
                c.inlier = False
                c.reason = f"two-size: smaller than the {self.params.two_size_classes} largest sizes seen"


FILTER = TwoSizeFilter
