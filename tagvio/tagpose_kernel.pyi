"""Type stub of the compiled tagvio.tagpose_kernel (tagpose_kernel.pyx has the docstrings)."""

import numpy as np
from numpy.typing import NDArray

def ippe_poses(
    xn: NDArray[np.float64],
    undist: NDArray[np.float64],
    half: NDArray[np.float64],
    K: NDArray[np.float64],
    iters: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]: ...
