"""Type stub of the compiled tagvio.camera_kernel (camera_kernel.pyx has the docstrings)."""

import numpy as np
from numpy.typing import NDArray

MAX_ITER: int
EPS_PX: float

def undistort_plumb_bob(
    px: NDArray[np.float64], fx: float, fy: float, cx: float, cy: float, D: NDArray[np.float64]
) -> NDArray[np.float64]: ...
