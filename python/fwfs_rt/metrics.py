"""Error measures and detector noise used by the studies and the tests."""

from __future__ import annotations

import numpy as np

from ._checks import real_number

__all__ = ["piston_free", "relative_rms_error", "rms", "add_photon_noise"]


def piston_free(phase, pupil) -> np.ndarray:
    """The phase values on the pupil pixels (flattened) with their mean removed [rad]."""
    on = np.asarray(pupil) > 0
    v = np.asarray(phase, dtype=np.float64)[on]
    return v - v.mean()


def rms(phase, pupil) -> float:
    """RMS over the pupil, piston removed [rad]."""
    return float(np.sqrt(np.mean(piston_free(phase, pupil) ** 2)))


def relative_rms_error(estimate, truth, pupil) -> float:
    """``rms(estimate - truth) / rms(truth)`` over the pupil, piston removed."""
    t = rms(truth, pupil)
    if t == 0:
        raise ValueError("truth: has zero rms over the pupil; a relative error is undefined")
    return rms(np.asarray(estimate, dtype=np.float64) - np.asarray(truth, dtype=np.float64),
               pupil) / t


def add_photon_noise(frame, photons_per_pixel: float, rng: np.random.Generator) -> np.ndarray:
    """Poisson photon noise on a frame in model units (flux ``sum chi^2``: about 1 per
    pupil pixel for a phase mask), `photons_per_pixel` photons for a model value of 1.
    Returns the noisy frame in model units (float64)."""
    n = real_number("photons_per_pixel", photons_per_pixel, minimum=0.0, strict_minimum=True)
    f = np.asarray(frame, dtype=np.float64)
    if np.any(f < 0) or not np.all(np.isfinite(f)):
        raise ValueError("frame: expected finite intensities >= 0")
    return rng.poisson(f * n) / n
