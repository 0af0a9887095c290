"""Type stub of the compiled tagvio.obs_kernel (obs_kernel.pyx has the docstrings)."""

from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

def gather(
    tags: list[Any], row_of: dict[int, int]
) -> tuple[NDArray[np.intp], NDArray[np.int64], F64, F64, list[Any]]: ...
def body_poses(
    flat: F64, scale: F64, rows: NDArray[np.intp], T_WA_all: F64, T_CB: F64, q_map_all: F64
) -> tuple[F64, F64, F64]: ...
def raw_metric_plumb_bob(U: F64, fx: float, fy: float, cx: float, cy: float, D: F64, h: float) -> F64: ...
