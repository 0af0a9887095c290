"""Type stub of the compiled tagvio.pnp_kernel (pnp_kernel.pyx has the docstrings)."""

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

def lm_pose(
    R: F64,
    t: F64,
    X: F64,
    U: F64,
    W: F64 | None,
    loss: str,
    scale: float,
    max_iter: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> tuple[F64, F64, F64, F64]: ...
def residuals(
    R: F64, t: F64, X: F64, U: F64, W: F64 | None, fx: float, fy: float, cx: float, cy: float
) -> tuple[F64, F64]: ...
def sq_errors(hyp: F64, X: F64, U: F64, W: F64 | None, fx: float, fy: float, cx: float, cy: float) -> F64: ...
def normal_matrix(Xc: F64, W: F64 | None, fx: float, fy: float) -> F64: ...
