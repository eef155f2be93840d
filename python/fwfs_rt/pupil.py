"""Pupil masks on the detector-sampled grid."""

from __future__ import annotations

import numpy as np

from . import _core
from ._checks import integer, real_number

__all__ = ["disc_pupil"]


def disc_pupil(N: int, D: float, obstruction: float = 0.0) -> np.ndarray:
    """Disc pupil of diameter `D` [pixels] on an `N x N` grid, centred at
    ((N-1)/2, (N-1)/2), with an optional central obstruction (fraction of `D`).

    A pixel is inside when its centre lies at distance r from the pupil centre with
    obstruction*D/2 <= r <= D/2. Returns a float64 (N, N) array of 0 and 1.
    """
    N = integer("N", N, minimum=2)
    D = real_number("D", D, minimum=0.0, maximum=N, strict_minimum=True)
    obstruction = real_number("obstruction", obstruction, minimum=0.0)
    if obstruction >= 1.0:
        raise ValueError(f"obstruction: expected a fraction of D in [0, 1), got {obstruction}")
    return _core.disc_pupil(N, D, obstruction)
