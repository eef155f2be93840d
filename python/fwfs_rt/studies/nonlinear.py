"""The non-linear regime of the pyramid: for growing phase rms, the error of a linear
reconstruction (least squares on the Jacobian at a flat wavefront) against NOPE from
flat and NOPE seeded by the linear result (noise-free, the model exact).

The linear reconstructor is the pseudo-inverse of ``J = I'(0)`` on the piston-free
pupil phases, applied to ``s - I(0)``; singular values below 1e-6 of the largest are
dropped (none are, for the pyramid at these samplings).

Each phase rms is one work unit of a :class:`fwfs_rt.cluster.Sweep` (this process, a
local Dask cluster or an existing one); the pyramid's FFTW plans are estimated (the same
in every process), so the results are the same bit for bit wherever the units ran.
"""

from __future__ import annotations

import functools
import pathlib
import sys
from dataclasses import dataclass, field

import numpy as np

from .. import masks as masks_mod
from ..sim.atmosphere import von_karman_phase
from ..metrics import relative_rms_error
from ..nope import Nope
from ..pupil import disc_pupil
from ..sensor import Sensor
from ..cluster import Sweep
from ._common import write_csv
from .unseen_modes import piston_free_basis

__all__ = ["Regime", "LinearReconstructor", "nonlinear_regime", "write_outputs", "table"]

RMS_VALUES = (0.1, 0.5, 1.0, 1.5, 2.0, 3.0)
METHODS = ("linear", "NOPE from flat", "NOPE seeded by linear")


class LinearReconstructor:
    """Least squares on the Jacobian at a flat wavefront: ``phi = R (s - I(0))``."""

    def __init__(self, sensor: Sensor, rcond: float = 1e-6):
        J, self.index = sensor.jacobian()
        B = piston_free_basis(self.index.size)
        u, s, vt = np.linalg.svd(J @ B, full_matrices=False)
        keep = s > rcond * s[0]
        self.R = (B @ vt[keep].T) @ ((u[:, keep] / s[keep]).T)
        self.reference = sensor.intensity(np.zeros((sensor.N, sensor.N))).astype(np.float64)
        self.N = sensor.N

    def reconstruct(self, frame) -> np.ndarray:
        phi = np.zeros(self.N * self.N)
        phi[self.index] = self.R @ (np.asarray(frame, np.float64) - self.reference).ravel()
        return phi.reshape(self.N, self.N)


@dataclass
class Regime:
    N: int
    D: float
    iterations: int
    rms_values: tuple
    errors: dict = field(default_factory=dict)   # method -> array over rms_values


@functools.lru_cache(maxsize=1)
def _setup(N: int, D: float):
    """The pupil, the pyramid (estimated FFTW plans: the same in every process) and its
    least-squares reconstructor: built once per process."""
    pupil = disc_pupil(N, D)
    sensor = Sensor(pupil, masks_mod.pyramid(N, N // 4), dtype="float64", planner="estimate")
    return pupil, sensor, LinearReconstructor(sensor)


def _point(N: int, D: float, shape: np.ndarray, iterations: int, rms: float) -> dict:
    """One phase rms (a work unit): the three methods' relative errors on ``rms * shape``
    (`shape`: the phase of 1 rad rms, made once by the caller)."""
    pupil, sensor, linear = _setup(N, D)
    truth = shape * rms
    frame = sensor.intensity(truth)
    lin = linear.reconstruct(frame)
    nope = Nope(sensor, iterations=iterations)
    return {"linear": relative_rms_error(lin, truth, pupil),
            "NOPE from flat": relative_rms_error(nope.reconstruct(frame).phase, truth, pupil),
            "NOPE seeded by linear": relative_rms_error(nope.reconstruct(frame, phi0=lin).phase,
                                                        truth, pupil)}


def nonlinear_regime(N: int = 128, D: float = 32, rms_values=RMS_VALUES, iterations: int = 100,
                     seed: int = 1, progress=True, workers: int = 1, scheduler=None) -> Regime:
    """The three methods at each of `rms_values` [rad]. Each rms value is one work unit of
    a :class:`fwfs_rt.cluster.Sweep` of `workers` processes (1: this process) or at
    `scheduler` (each process builds the Jacobian and the reconstructor once): the
    results are the same bit for bit wherever they ran. `progress` shows a bar, then
    one line per rms value."""
    res = Regime(N, D, iterations, tuple(float(r) for r in rms_values))
    shape = von_karman_phase(N, D, rms=1.0, seed=seed) * (disc_pupil(N, D) > 0)
    unit = functools.partial(_point, int(N), float(D), shape, int(iterations))
    try:
        with Sweep(workers, scheduler) as sweep:
            points = sweep.map(unit, res.rms_values, progress=progress, label="nonlinear",
                               unit="rms value")
    finally:
        _setup.cache_clear()     # this process's copy (the least-squares matrix is large)
    res.errors = {m: np.array([p[m] for p in points]) for m in METHODS}
    if progress:
        for i, r in enumerate(res.rms_values):
            print(f"{r:g} rad rms: " + ", ".join(f"{m} {res.errors[m][i]:.2e}" for m in METHODS),
                  file=sys.stderr)
    return res


def write_outputs(res: Regime, out_dir) -> list[pathlib.Path]:
    from ..plots import regime_plot

    out = pathlib.Path(out_dir)
    csv_path = write_csv(out / "nonlinear.csv", ["phase_rms_rad", *METHODS],
                         ([r, *(f"{res.errors[m][i]:.6e}" for m in METHODS)]
                          for i, r in enumerate(res.rms_values)))
    p = regime_plot(res.rms_values, res.errors, out / "nonlinear.png",
                    f"4-sided pyramid, N = {res.N}, D = {res.D:g}, noise-free; NOPE "
                    f"{res.iterations} iterations")
    return [csv_path, p]


def table(res: Regime) -> str:
    lines = ["| phase rms [rad] | " + " | ".join(METHODS) + " |", "|---|---|---|---|"]
    for i, r in enumerate(res.rms_values):
        lines.append(f"| {r:g} | " + " | ".join(f"{res.errors[m][i]:.2e}" for m in METHODS) + " |")
    return "\n".join(lines)
