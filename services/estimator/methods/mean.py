"""``mean``: no outlier removal; every tag enters the weighted means (thesis section 3.6.2)."""

from __future__ import annotations

from services.estimator.config import Params
from services.estimator.core import Candidate
from services.estimator.thesis import FilterContext

NAME = "mean"


class MeanFilter:
    """Keeps everything."""

    name = NAME

    def __init__(self, params: Params) -> None:
        self.params = params

    def apply(self, cands: list[Candidate], ctx: FilterContext) -> None:
        """Nothing to reject."""


FILTER = MeanFilter
