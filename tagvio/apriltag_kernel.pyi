"""Type stub of the compiled tagvio.apriltag_kernel (apriltag_kernel.pyx has the docstrings)."""

import numpy as np
from numpy.typing import NDArray

DETECTION_BYTES: int

def read_detections(
    data: int, n: int, offset: float
) -> tuple[
    NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]
]: ...
