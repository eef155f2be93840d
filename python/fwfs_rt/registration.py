"""Mirror-to-sensor registration and actuator health from push-pull data an RTC has.

A real-time controller recalibrates by push-pull: the interaction matrix ``D`` (signal
per unit command, one column per actuator) measured on the instrument. Compared with
the one measured before (``D_ref``, at the registration the pipeline's model has), it
tells two things without any knowledge of the fault:

- **a misregistration** (the sensor sees the mirror shifted by ``delta`` pixels): ``D``
  is fitted, by least squares over ``delta = (dy, dx)``, with the interaction matrix of
  the mirror moved by ``delta`` as the reference calibration predicts it (each
  actuator's moved influence interpolated by its neighbours', whose responses ``D_ref``
  holds; :func:`identify_shift`). :func:`model_interaction` gives the sensor model's
  own prediction, which at detector sampling is too coarse for this;
- **a dead or stuck actuator**: its column's response is far below the one it had
  (:func:`unresponsive`).

The pipeline is then re-registered: its mirror's influence functions are moved to where
the sensor sees them (``FriedDM(shift=...)``: NOPE's seed phase ``H c0`` and its
commands fit, in the sensor's frame), stuck actuators are frozen in the fit and left out
of the MVM (:meth:`fwfs_rt.MVM.without`), and the whole is handed over by
:meth:`fwfs_rt.Pipeline.reconfigure` (:class:`fwfs_rt.sim.faults.Supervisor` does it).
"""

from __future__ import annotations

import numpy as np

from ._checks import real_number
from .mirror import FriedDM
from .sensor import Sensor

__all__ = ["model_interaction", "identify_shift", "unresponsive"]


def model_interaction(sensor: Sensor, dm: FriedDM, shift, signal: str = "full-frame",
                      amplitude: float = 0.01) -> np.ndarray:
    """The push-pull interaction matrix of the sensor model with the mirror registered at
    `shift` (dy, dx) [pixels] (the same signal and amplitude as the MVM's)."""
    from .reconstructors import MVM

    return MVM(sensor, dm.registered(shift=tuple(float(v) for v in shift)), signal=signal,
               amplitude=amplitude).interaction


def unresponsive(measured, reference, dm: FriedDM, ratio: float = 0.1) -> np.ndarray:
    """Indices (command order) of the interior actuators (their whole 3 x 3 neighbourhood
    active) whose push-pull response (column norm of the interaction matrix `measured`)
    is below `ratio` times the one they had in `reference`. A stuck actuator has none
    (its push and pull frames are equal: ratio 0 up to the measurement noise), while a
    live interior one keeps most of its response through a misregistration of a
    fraction of a pitch. Edge actuators are not judged: a misregistration can move an
    edge actuator's footprint out of the sensor's pupil, which also silences it (seen
    with a 0.5-pixel shift on the small telescope of tests/test_registration.py)."""
    m, r = np.asarray(measured, np.float64), np.asarray(reference, np.float64)
    if m.ndim != 2 or m.shape != r.shape or m.shape[1] != dm.actuators:
        raise ValueError(f"measured, reference: expected two (signal, {dm.actuators}) interaction matrices, "
                         f"got {m.shape} and {r.shape}")
    ratio = real_number("ratio", ratio, minimum=0.0, maximum=1.0)
    nm, nr = np.linalg.norm(m, axis=0), np.linalg.norm(r, axis=0)
    interior = np.all(_neighbours(dm) >= 0, axis=1)
    return np.flatnonzero(interior & (nr > 0) & (nm < ratio * nr))


def _neighbours(dm: FriedDM):
    """For each active actuator (command order) the command index of its 3 x 3
    neighbourhood on the actuator grid, offsets (ky, kx) in {-1, 0, 1} in raster order
    (-1 where the neighbour is not active)."""
    k = dm.n + 1
    where = np.full(k * k, -1)
    grid = np.flatnonzero(dm.active.ravel())
    where[grid] = np.arange(len(grid))
    i, j = np.divmod(grid, k)
    out = np.full((len(grid), 9), -1)
    for m, (dy, dx) in enumerate((a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)):
        y, x = i + dy, j + dx
        ok = (y >= 0) & (y < k) & (x >= 0) & (x < k)
        out[ok, m] = where[y[ok] * k + x[ok]]
    return out


def _weights(delta) -> np.ndarray:
    """The 9 bilinear weights of the 3 x 3 neighbourhood (raster order) that interpolate
    an actuator moved by `delta` (dy, dx) [pitches], |delta| <= 1 per axis."""
    def w1(d):
        return np.array([max(0.0, -d), 1.0 - abs(d), max(0.0, d)])
    return np.outer(w1(delta[0]), w1(delta[1])).ravel()


def identify_shift(measured, reference, dm: FriedDM, exclude=(), search: float = 1.0,
                   resolution: float = 1e-3) -> dict:
    """The mirror shift (dy, dx) [pixels of dm's grid, within `search` pitches per axis]
    that explains the interaction matrix `measured` from `reference` (measured at dm's
    registration). The push-pull response is linear in the phase, so the response of an
    actuator moved by delta is that of its influence function moved by delta; on the
    Fried mirror's bilinear influences that is, to the interpolation of a hat function by
    its neighbours, the bilinear interpolation of the reference columns of its 3 x 3
    neighbourhood, ``D(delta) = sum_k w_k(delta) D_ref[:, nb_k]``. The least-squares misfit
    ``||measured - D(delta)||`` over the actuators whose whole neighbourhood is active and
    not in `exclude` (e.g. stuck ones) is a quadratic form in the 9 weights (its 9 x 9
    Gram matrix is formed once), minimised over a grid of step 0.05 pitch and then
    refined by halving the step down to `resolution` pitch.

    Why not the sensor model: the detector-sampled model's prediction of the change
    ``D_model(delta) - D_model(0)`` differs from the fine truth's by 70 % at 8 pixels
    across (tests/test_registration.py measured it), which biased a 0.5-pixel shift to
    0.24; the reference calibration is the instrument itself.

    Returns a dict: ``shift`` (dy, dx) [grid pixels] relative to dm's registration,
    ``misfit`` and ``misfit_zero`` (``||measured - D(delta)|| / ||measured - reference||``
    at the identified shift and at zero: 1 by definition), ``actuators`` (how many
    columns the fit used).
    """
    m, r = np.asarray(measured, np.float64), np.asarray(reference, np.float64)
    if m.ndim != 2 or m.shape != r.shape or m.shape[1] != dm.actuators:
        raise ValueError(f"measured, reference: expected two (signal, {dm.actuators}) interaction "
                         f"matrices, got {m.shape} and {r.shape}")
    search = real_number("search", search, minimum=0.0, maximum=1.0, strict_minimum=True)
    resolution = real_number("resolution", resolution, minimum=0.0, strict_minimum=True)
    nb = _neighbours(dm)
    use = np.all(nb >= 0, axis=1)
    use[np.asarray(exclude, dtype=np.int64)] = False
    for k in np.asarray(exclude, dtype=np.int64):        # nor any column interpolated from them
        use &= ~np.any(nb == k, axis=1)
    if not use.any():
        raise ValueError("exclude: no actuator with an active neighbourhood is left to fit")
    A = [r[:, nb[use, k]].ravel() for k in range(9)]
    M = m[:, use].ravel()
    G = np.array([[a @ b for b in A] for a in A])
    b = np.array([M @ a for a in A])
    c = float(M @ M)

    def misfit2(delta):
        w = _weights(delta)
        return max(0.0, c - 2 * w @ b + w @ G @ w)

    step = 0.05
    axis = np.arange(-search, search + step / 2, step)
    best = min(((y, x) for y in axis for x in axis), key=misfit2)
    while step > resolution:
        step /= 2
        around = [(min(search, max(-search, best[0] + a * step)), min(search, max(-search, best[1] + e * step)))
                  for a in (-1, 0, 1) for e in (-1, 0, 1)]
        best = min(around, key=misfit2)
    zero = float(np.linalg.norm((m - r)[:, use]))
    pitch = dm.pitch
    return {"shift": (float(best[0]) * pitch, float(best[1]) * pitch),
            "misfit": float(np.sqrt(misfit2(best))) / zero if zero > 0 else 0.0,
            "misfit_zero": 1.0 if zero > 0 else 0.0, "actuators": int(use.sum())}
