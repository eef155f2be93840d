"""Atmospheric phase screens on the detector-sampled grid.

The screens come from the maintained library `aotools`
(``aotools.turbulence.infinitephasescreen.PhaseScreenKolmogorov``, whose statistics
follow the von Karman structure function with outer scale ``L0``); this module fixes
the pixel scale from the pupil, removes the piston over the pupil and optionally sets
the rms. Phases are in radians at the wavelength at which ``r0`` is given.
"""

from __future__ import annotations

import numpy as np

from ._checks import integer, real_number
from .pupil import disc_pupil

__all__ = ["von_karman_phase"]


def von_karman_phase(N: int, D: float, *, telescope_diameter: float = 8.0, r0: float = 0.15,
                     L0: float = 25.0, rms: float | None = None,
                     seed: int | None = 0) -> np.ndarray:
    """One von Karman phase screen [rad] on the `N x N` grid, piston-free over the pupil.

    N: grid size [pixels], >= 2.
    D: pupil diameter [pixels], ``0 < D <= N``; the pixel scale is
        ``telescope_diameter / D`` [m/pixel].
    telescope_diameter: diameter of the telescope pupil [m], > 0.
    r0: Fried parameter [m] at the sensing wavelength, > 0.
    L0: outer scale [m], > 0.
    rms: if given, the screen is scaled so that its rms over the pupil is `rms` [rad]
        (>= 0); if None the amplitude follows from `r0`.
    seed: seed (integer >= 0) of the random generator: the same seed gives the same
        screen. None draws a fresh, non-reproducible screen.

    The piston (mean over the pixels of ``disc_pupil(N, D)``) is removed from the whole
    grid, so the mean over the pupil is 0 to rounding; pixels outside the pupil keep
    the screen's values (the sensor multiplies by the pupil anyway). Returns a new
    C-contiguous float64 (N, N) array.
    """
    N = integer("N", N, minimum=2)
    D = real_number("D", D, minimum=0.0, maximum=N, strict_minimum=True)
    telescope_diameter = real_number("telescope_diameter", telescope_diameter, minimum=0.0,
                                     strict_minimum=True)
    r0 = real_number("r0", r0, minimum=0.0, strict_minimum=True)
    L0 = real_number("L0", L0, minimum=0.0, strict_minimum=True)
    if rms is not None:
        rms = real_number("rms", rms, minimum=0.0)
    if seed is not None:
        seed = integer("seed", seed, minimum=0)

    pupil = disc_pupil(N, D) > 0
    if not pupil.any():
        raise ValueError(f"D: the disc pupil of diameter {D:g} pixels covers no pixel centre "
                         f"of the {N} x {N} grid; expected a larger D")

    # Imported here: aotools pulls in numba and scipy (about a second), which the rest of
    # the package does not need. It emits no warnings (checked with aotools 1.0.8).
    from aotools.turbulence.infinitephasescreen import PhaseScreenKolmogorov

    screen = PhaseScreenKolmogorov(N, telescope_diameter / D, r0, L0, random_seed=seed)
    phase = np.array(screen.scrn, dtype=np.float64, order="C", copy=True)
    if phase.shape != (N, N) or not np.isfinite(phase).all():  # guards a change in aotools
        raise RuntimeError(f"aotools returned a screen of shape {phase.shape} "
                           f"(expected ({N}, {N})) or with non-finite values")

    phase -= phase[pupil].mean()
    # a second pass takes the rounding residual of the first down to ~1e-16 relative
    phase -= phase[pupil].mean()
    if rms is not None:
        current = float(np.sqrt(np.mean(phase[pupil] ** 2)))
        if current == 0.0 and rms > 0.0:
            raise ValueError("rms: the screen is flat over the pupil (a pupil of one pixel?); "
                             "it cannot be scaled to a given rms")
        phase *= rms / current if current > 0.0 else 0.0
    return phase
