"""The paper's sensor comparison (sec. 4.1, docs/spec.md section 6 item 1): every catalogue sensor,
one von Karman phase in the linear regime, NOPE from flat, noise-free and with photon
noise; relative RMS wavefront error (piston removed) against iteration.

The paper tuned its parameters for the 4-sided pyramid; here every sensor uses the same
steepest-descent step rule, which needs no tuning.

Each sensor is one work unit of a :class:`fwfs_rt.cluster.Sweep` (this process, a local
Dask cluster or an existing one). A unit depends on its task alone: the phase comes from
`seed`, the photon noise from a seed of its own per sensor (:func:`noise_seed`), and the
sensors' FFTW plans are estimated (the same in every process), so the results are the
same bit for bit wherever the units ran.
"""

from __future__ import annotations

import functools
import pathlib
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from ..cluster import Sweep
from ..sim.atmosphere import von_karman_phase
from ..metrics import add_photon_noise, relative_rms_error
from ..nope import Nope
from ..pupil import disc_pupil
from ..sensor import Sensor
from ._common import catalogue, pick_sensors, write_csv

__all__ = ["SensorComparison", "compare_sensors", "noise_seed", "write_outputs", "table"]


@dataclass
class SensorComparison:
    """Errors per sensor: ``errors[noise][name]`` is the relative RMS error after each
    iteration (index k: after k+1 updates), ``residuals[noise][name]`` the final
    residual phase [rad] on the grid; noise is ``"noise-free"`` or ``"photon noise"``;
    ``seconds[name]`` the sensor's work unit's time (both cases)."""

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


def noise_seed(seed: int, name: str) -> np.random.SeedSequence:
    """The photon-noise seed of sensor `name`: a child of ``SeedSequence(seed)`` keyed by
    the name (its CRC-32), so a sensor's noise depends on the seed and its name alone,
    not on which other sensors run, in which order or where."""
    return np.random.SeedSequence(seed, spawn_key=(zlib.crc32(name.encode()),))


def _sensor_run(N: int, D: float, truth: np.ndarray, seed: int, iterations: int, photons: float,
                backend: str, planner: str, name: str) -> dict:
    """One sensor (a work unit): NOPE from flat on the noise-free and the noisy frame of
    the phase `truth` (made once, by the caller)."""
    t0 = time.perf_counter()
    # an aligned copy: an array unpickled from a Dask message may sit unaligned in its
    # buffer, and the sensor takes aligned C-contiguous arrays only
    truth = np.array(truth, dtype=np.float64, order="C", copy=True)
    pupil = disc_pupil(N, D)
    on = pupil > 0
    kw = dict(planner=planner) if backend == "cpp" else {}
    sensor = Sensor(pupil, catalogue(N, D)[name], dtype="float64", backend=backend, **kw)
    clean = sensor.intensity(truth)
    noisy = add_photon_noise(clean, photons, np.random.default_rng(noise_seed(seed, name)))
    out = dict(errors={}, residuals={})
    for noise, frame in (("noise-free", clean), ("photon noise", noisy)):
        r = Nope(sensor, iterations=iterations).reconstruct(frame, record=True)
        errs = np.array([relative_rms_error(h, truth, pupil) for h in r.history])
        if len(errs) < iterations:   # a guard or a stationary point stopped early
            errs = np.concatenate([errs, np.full(iterations - len(errs),
                                                 errs[-1] if len(errs) else 1.0)])
        out["errors"][noise] = errs
        out["residuals"][noise] = (r.phase - truth) * on
    out["seconds"] = time.perf_counter() - t0
    return out


def compare_sensors(N: int = 128, D: float = 32, rms: float = 0.2, seed: int = 1,
                    iterations: int = 100, photons: float = 1e4, names=None,
                    progress=True, backend: str = "cpp", planner: str = "estimate",
                    workers: int = 1, scheduler=None) -> SensorComparison:
    """Run the comparison. `rms` [rad] over the pupil sets the linear regime; `photons`
    per pupil pixel sets the photon noise (drawn per sensor from :func:`noise_seed`);
    `names` picks catalogue sensors (default all); `backend` is the sensor's (``"cpp"``
    or ``"taichi"``), `planner` the C++ sensor's FFTW planning (``"estimate"``: the same
    plans, hence the same rounding, in every process).

    Each sensor is one work unit of a :class:`fwfs_rt.cluster.Sweep` of `workers`
    processes (1: this process) or at `scheduler`: the results are the same bit for bit
    wherever they ran. `progress` shows a bar of the sensors done."""
    pupil, _, names = pick_sensors(N, D, names)
    if backend not in ("cpp", "taichi"):
        raise ValueError(f"backend: expected 'cpp' or 'taichi', got {backend!r}")
    truth = von_karman_phase(N, D, rms=rms, seed=seed) * (pupil > 0)
    res = SensorComparison(N, D, rms, photons, iterations, truth, pupil)
    unit = functools.partial(_sensor_run, int(N), float(D), truth, int(seed), int(iterations),
                             float(photons), backend, planner)
    with Sweep(workers, scheduler) as sweep:
        runs = sweep.map(unit, names, progress=progress, label="compare-sensors", unit="sensor")
    for noise in ("noise-free", "photon noise"):
        res.errors[noise] = {n: r["errors"][noise] for n, r in zip(names, runs)}
        res.residuals[noise] = {n: r["residuals"][noise] for n, r in zip(names, runs)}
    res.seconds = {n: r["seconds"] for n, r in zip(names, runs)}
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
