"""The paper's sensor comparison (sec. 4.1, docs/spec.md section 6 item 1): every catalogue sensor,
one von Karman phase in the linear regime, NOPE from flat, noise-free and with photon
noise; relative RMS wavefront error (piston removed) against iteration.

The paper tuned its parameters for the 4-sided pyramid; here every sensor uses the same
steepest-descent step rule, which needs no tuning.
"""

from __future__ import annotations

import pathlib
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ..sim.atmosphere import von_karman_phase
from ..metrics import add_photon_noise, relative_rms_error
from ..nope import Nope
from ..sensor import Sensor
from ._common import pick_sensors, write_csv

__all__ = ["SensorComparison", "compare_sensors"]


@dataclass
class SensorComparison:
    """Errors per sensor: ``errors[noise][name]`` is the relative RMS error after each
    iteration (index k: after k+1 updates), ``residuals[noise][name]`` the final
    residual phase [rad] on the grid; noise is ``"noise-free"`` or ``"photon noise"``."""

    N: int
    D: float
    rms: float
    photons: float
    iterations: int
    truth: np.ndarray
    pupil: np.ndarray
    errors: dict = field(default_factory=dict)
    residuals: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)

    def final(self, noise: str, name: str) -> float:
        return float(self.errors[noise][name][-1])

    def at(self, noise: str, name: str, k: int) -> float:
        """Error after k updates (k >= 1)."""
        e = self.errors[noise][name]
        return float(e[min(k, len(e)) - 1])


def compare_sensors(N: int = 128, D: float = 32, rms: float = 0.2, seed: int = 1,
                    iterations: int = 100, photons: float = 1e4, names=None,
                    progress=True, backend: str = "cpp") -> SensorComparison:
    """Run the comparison. `rms` [rad] over the pupil sets the linear regime; `photons`
    per pupil pixel sets the photon noise; `names` picks catalogue sensors (default all);
    `backend` is the sensor's (``"cpp"`` or ``"taichi"``)."""
    pupil, catalogue, names = pick_sensors(N, D, names)
    truth = von_karman_phase(N, D, rms=rms, seed=seed) * (pupil > 0)
    res = SensorComparison(N, D, rms, photons, iterations, truth, pupil)
    rng = np.random.default_rng(seed)
    for noise in ("noise-free", "photon noise"):
        res.errors[noise], res.residuals[noise], res.seconds[noise] = {}, {}, {}
    for i, name in enumerate(names):
        t0 = time.perf_counter()
        sensor = Sensor(pupil, catalogue[name], dtype="float64", backend=backend)
        clean = sensor.intensity(truth)
        frames = {"noise-free": clean, "photon noise": add_photon_noise(clean, photons, rng)}
        for noise, frame in frames.items():
            r = Nope(sensor, iterations=iterations).reconstruct(frame, record=True)
            hist = r.history
            errs = np.array([relative_rms_error(h, truth, pupil) for h in hist])
            if len(errs) < iterations:   # a guard or a stationary point stopped early
                errs = np.concatenate([errs, np.full(iterations - len(errs),
                                                     errs[-1] if len(errs) else 1.0)])
            res.errors[noise][name] = errs
            res.residuals[noise][name] = (r.phase - truth) * (pupil > 0)
        res.seconds["noise-free"][name] = time.perf_counter() - t0
        if progress:
            print(f"[{i + 1}/{len(names)}] {name}: relative error after {iterations} iterations "
                  f"{res.final('noise-free', name):.2e} noise-free, "
                  f"{res.final('photon noise', name):.2e} with photon noise "
                  f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return res


def write_outputs(res: SensorComparison, out_dir) -> list[pathlib.Path]:
    """Write the CSV, the convergence plot and the residual maps; returns the paths."""
    from ..plots import convergence_plot, residual_maps

    out = pathlib.Path(out_dir)
    csv_path = write_csv(out / "sensor_comparison.csv",
                         ["sensor", "noise", "iteration", "relative_rms_error"],
                         ([name, noise, k, f"{e:.6e}"] for noise, per in res.errors.items()
                          for name, errs in per.items() for k, e in enumerate(errs, start=1)))
    title = (f"NOPE from flat, von Karman phase {res.rms:g} rad rms, N = {res.N}, D = {res.D:g}; "
             f"photon noise {res.photons:g} photons per pupil pixel")
    p1 = convergence_plot(res.errors, out / "sensor_comparison.png", title)
    p2 = residual_maps(res.residuals["noise-free"], res.pupil, out / "sensor_residuals.png",
                       f"Residual phase after {res.iterations} NOPE iterations (noise-free) [rad]")
    return [csv_path, p1, p2]


def table(res: SensorComparison) -> str:
    """A Markdown table of the errors after 10, 30 and all iterations."""
    k = res.iterations
    cols = sorted({min(10, k), min(30, k), k})
    head = "| sensor | " + " | ".join(f"after {c}" for c in cols) + f" | after {k}, photon noise |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for name in res.errors["noise-free"]:
        vals = " | ".join(f"{res.at('noise-free', name, c):.2e}" for c in cols)
        lines.append(f"| {name} | {vals} | {res.final('photon noise', name):.2e} |")
    return "\n".join(lines)
