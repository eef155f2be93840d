"""Sensitivity and linear range of every catalogue sensor, and of the pyramid as its
modulation grows: the trade-off behind the SD-factor (the NOPE paper, sec. 2; docs/spec.md
section 2.1).

For a piston-free mode `h` of 1 rad rms over the pupil and the flat-wavefront frame
``I0 = I(0)`` (flux ``n0 = sum I0``):

- **Sensitivity** ``s(h) = sqrt(sum_p (I'(0) h)_p^2 / I0_p) / sqrt(n0)``, the sum over the
  pixels with ``I0_p > 1e-9 max I0``: the square root of the Fisher information per
  photon of the mode's amplitude with photon noise alone. With ``n`` photons in the frame
  the smallest unbiased error of the amplitude is ``1 / (s sqrt(n))`` [rad rms]. A phase
  measurement by photons is bounded by ``s <= 2`` (each photon carries at most 4 units of
  Fisher information per rad^2 of phase); 0 for a mode in the null space.
- **Linear range** ``L(h)``: the smallest amplitude ``a > 0`` [rad rms] at which the
  linear estimate of the mode's amplitude from the frame, ``r(a) = <d, I(a h) - I0> /
  <d, d>`` with ``d = I'(0) h`` (a least-squares projection on the mode's response, as an
  interaction matrix does), is off by 10 %: ``abs(r(a)/a - 1) = 0.1``. Found on a
  logarithmic scan of ``a`` from 0.01 to 10 rad (36 points) and refined by 10 bisections
  between the last amplitude within 10 % and the first outside; ``inf`` when the scan
  never leaves the 10 % band.
- **SD-factor** ``SD(h) = s(h) L(h)`` [rad]: a sensor cannot raise one without lowering
  the other (the modulated pyramid trades sensitivity for linear range).

The modes: Zernike tilt x, tilt y, defocus, 0-degree astigmatism and coma x, and the
Fourier modes ``cos(2 pi f x / D)`` and ``cos(2 pi f y / D)`` at ``f`` = 1, 2, 4, 8 and 12
cycles per pupil (those below the pupil's Nyquist limit ``D/2``), each made piston-free and scaled to 1 rad rms over the pupil. Beside
them, for the roof and the iQuad, the null-space dimension and the weakest-seen mode of
the Jacobian at flat (:mod:`fwfs_rt.studies.unseen_modes`), whose sensitivity and linear
range are measured the same way (for the x-roof that mode lies in its null space).

Each sensor is one work unit of a :class:`fwfs_rt.cluster.Sweep` (this process, a local
Dask cluster or an existing one): the results are the same wherever they run (the
sensors' FFTW plans are estimated, not measured, so every process makes the same plans).
"""

from __future__ import annotations

import functools
import math
import pathlib
from dataclasses import dataclass, field

import numpy as np

from .. import masks as masks_mod
from ..cluster import Sweep
from ..modes import NOLL_NAMES, zernike_basis
from ..pupil import disc_pupil
from ..sensor import Sensor
from ._common import catalogue as _catalogue, write_csv

__all__ = ["SDFactor", "sd_factor", "sensitivity", "linear_range", "study_modes", "frequencies",
           "write_outputs",
           "table", "MODULATIONS", "UNSEEN_SENSORS", "TOLERANCE"]

#: Modulation radii [lambda/D] of the pyramid series (0 is the catalogue's pyramid).
MODULATIONS = (1.0, 2.0, 3.0, 5.0)
#: Sensors whose unseen modes are shown beside the table.
UNSEEN_SENSORS = ("x_roof", "iquad")
#: The linear range's gain error.
TOLERANCE = 0.1
ZERNIKES = (2, 3, 4, 6, 8)
FREQUENCIES = (1, 2, 4, 8, 12)
DARK = 1e-9          # pixels of the flat frame below DARK * max carry no photon information
A_MIN, A_MAX, SCAN, BISECTIONS = 0.01, 10.0, 36, 10


def frequencies(D: float) -> tuple:
    """The Fourier modes' frequencies [cycles per pupil] below the pupil's Nyquist limit D/2."""
    return tuple(f for f in FREQUENCIES if f < D / 2)


def study_modes(pupil, D: float) -> dict:
    """The study's modes: name -> (N, N) piston-free map of 1 rad rms over the pupil."""
    on = pupil > 0
    N = pupil.shape[0]
    zb = zernike_basis(pupil, count=max(ZERNIKES))
    out = {}
    for j in ZERNIKES:
        m = np.zeros((N, N))
        m[on] = zb[j - 1]
        out[NOLL_NAMES[j]] = m
    y, x = (np.mgrid[:N, :N] - (N - 1) / 2) / D
    for f in frequencies(D):
        for axis, c in (("x", x), ("y", y)):
            out[f"cos {f}/pupil along {axis}"] = np.cos(2 * np.pi * f * c)
    return {k: _unit(v, on) for k, v in out.items()}


def _unit(m, on) -> np.ndarray:
    m = np.where(on, m - m[on].mean(), 0.0)
    return m / np.sqrt(np.mean(m[on] ** 2))


def sensitivity(sensor: Sensor, h, I0=None) -> float:
    """``s(h)`` of the module docstring (h: a piston-free mode of 1 rad rms)."""
    I0 = sensor.intensity(np.zeros_like(h)) if I0 is None else I0
    d = sensor.derivative(np.zeros_like(h), h)
    lit = I0 > DARK * I0.max()
    return float(np.sqrt(np.sum(d[lit] ** 2 / I0[lit]) / I0.sum()))


def linear_range(sensor: Sensor, h, I0=None, tolerance: float = TOLERANCE) -> float:
    """``L(h)`` of the module docstring [rad rms]; inf beyond the scan, nan for an unseen mode."""
    zero = np.zeros_like(h)
    I0 = sensor.intensity(zero) if I0 is None else I0
    d = sensor.derivative(zero, h)
    dd = float(np.sum(d * d))
    if dd <= 1e-24 * float(np.sum(I0 * I0)):
        return math.nan

    def off(a):
        return abs(float(np.sum(d * (sensor.intensity(a * h) - I0))) / dd / a - 1.0) > tolerance

    amps = np.geomspace(A_MIN, A_MAX, SCAN)
    good = None
    for a in amps:
        if off(a):
            if good is None:       # already off at the smallest amplitude
                return float(a)
            lo, hi = good, a
            for _ in range(BISECTIONS):
                mid = math.sqrt(lo * hi)
                lo, hi = (lo, mid) if off(mid) else (mid, hi)
            return float(math.sqrt(lo * hi))
        good = a
    return math.inf


# ---- the work unit ----------------------------------------------------------------------
def _masks(name: str, N: int, D: float, modulation: float):
    if modulation > 0:
        return masks_mod.pyramid(N, N // 4, modulation=modulation, D=D)
    return _catalogue(N, D)[name]


def _measure(N: int, D: float, task: dict) -> dict:
    """One sensor: sensitivity and linear range of every mode (and, for the sensors of
    UNSEEN_SENSORS, of its weakest-seen mode)."""
    pupil = disc_pupil(N, D)
    # FFTW's estimated plans are the same in every process (measured ones may not be,
    # and their rounding differs): the results do not depend on where the task ran
    sensor = Sensor(pupil, _masks(task["name"], N, D, task["modulation"]), dtype="float64",
                    planner="estimate")
    I0 = sensor.intensity(np.zeros((N, N)))
    modes = study_modes(pupil, D)
    out = dict(task, modes={})
    unseen = None
    if task["name"] in UNSEEN_SENSORS and task["modulation"] == 0:
        from .unseen_modes import unseen_modes

        um = unseen_modes(N, D, names=[task["name"]], count=1, progress=False, planner="estimate")
        sigma, z, frac, nu = um.weakest_seen[task["name"]]
        unseen = dict(null_dimension=um.null_dimension[task["name"]],
                      null_zernike=um.null_zernike[task["name"]],
                      weakest_seen=dict(sigma=sigma, zernike=z, energy=frac, frequency=nu))
        modes["weakest mode (Jacobian SVD)"] = _unit(um.modes[task["name"]][0], pupil > 0)
    for mode, h in modes.items():
        s = sensitivity(sensor, h, I0)
        L = linear_range(sensor, h, I0) if s > 1e-6 else math.nan
        out["modes"][mode] = dict(sensitivity=s, linear_range=L, sd=s * L)
    out["unseen"] = unseen
    return out


@dataclass
class SDFactor:
    N: int
    D: float
    rows: list = field(default_factory=list)     # one dict per sensor (task order)

    def value(self, label: str, mode: str, key: str) -> float:
        for r in self.rows:
            if r["label"] == label:
                return r["modes"][mode][key]
        raise KeyError(label)


def sd_factor(N: int = 128, D: float = 32, names=None, modulations=MODULATIONS, workers: int = 1,
              scheduler=None, progress: bool = False) -> SDFactor:
    """Every catalogue sensor (or `names`), then the pyramid at each of `modulations`
    [lambda/D]; run on a :class:`fwfs_rt.cluster.Sweep` of `workers` (or at `scheduler`)."""
    catalogue = masks_mod.catalogue(N, D)       # checks N and D, names the sensors
    names = list(catalogue) if names is None else list(names)
    unknown = [n for n in names if n not in catalogue]
    if unknown:
        raise ValueError(f"names: unknown sensors {unknown}; expected some of {list(catalogue)}")
    for m in modulations:
        if not (isinstance(m, (int, float)) and math.isfinite(m) and m > 0):
            raise ValueError(f"modulations: expected radii > 0 [lambda/D], got {m!r}")
    tasks = [dict(label=n, name=n, modulation=0.0) for n in names]
    tasks += [dict(label=f"pyramid, modulation {m:g} lambda/D", name="pyramid", modulation=float(m))
              for m in modulations]
    with Sweep(workers, scheduler) as sweep:
        rows = sweep.map(functools.partial(_measure, int(N), float(D)), tasks, progress=progress,
                         label="sd-factor", unit="sensor")
    return SDFactor(int(N), float(D), rows)


# ---- outputs ----------------------------------------------------------------------------
SUMMARY = ("tilt x", "defocus", "cos 4/pupil along x")


def _fmt(v: float, spec: str = ".3g") -> str:
    return "unseen" if math.isnan(v) else (f"> {A_MAX:g}" if math.isinf(v) else format(v, spec))


def table(res: SDFactor) -> str:
    """Markdown: per sensor, s, L and SD for three modes, the weakest mode's sensitivity,
    and the unseen modes beside."""
    head = "| sensor | " + " | ".join(f"{m}: s | L [rad] | SD" for m in SUMMARY) + \
        " | least s (mode) | unseen modes at flat |"
    lines = [head, "|---|" + "---:|---:|---:|" * len(SUMMARY) + "---|---|"]
    for r in res.rows:
        cells = []
        for m in SUMMARY:
            v = r["modes"][m]
            cells += [f"{v['sensitivity']:.3f}", _fmt(v["linear_range"]), _fmt(v["sd"])]
        seen = {k: v for k, v in r["modes"].items() if not k.startswith("weakest")}
        least = min(seen, key=lambda k: seen[k]["sensitivity"])
        u = r["unseen"]
        if u is None:
            beside = "-"
        else:
            w = r["modes"]["weakest mode (Jacobian SVD)"]
            nz = u["null_zernike"]
            ws = u["weakest_seen"]
            beside = (f"null space of dimension {u['null_dimension']}"
                      + (f" (holds {nz[1]:.0%} of {nz[0]})" if nz else "")
                      + f"; weakest mode: s {w['sensitivity']:.2g}, L {_fmt(w['linear_range'])}"
                      + f"; weakest seen sigma/sigma_max {ws['sigma']:.2g} ({ws['zernike']} "
                        f"{ws['energy']:.0%}, {ws['frequency']:.1f} cycles/pupil)")
        lines.append(f"| {r['label']} | " + " | ".join(cells) +
                     f" | {seen[least]['sensitivity']:.3f} ({least}) | {beside} |")
    return "\n".join(lines)


def write_outputs(res: SDFactor, out_dir, command: str | None = None) -> list[pathlib.Path]:
    """sd_factor.csv (every sensor and mode), sd_factor.md (the table, and the command
    that made it) and sd_factor.png."""
    out = pathlib.Path(out_dir)
    rows = [[r["label"], r["name"], r["modulation"], mode, f"{v['sensitivity']:.6g}",
             f"{v['linear_range']:.6g}", f"{v['sd']:.6g}"]
            for r in res.rows for mode, v in r["modes"].items()]
    csv_path = write_csv(out / "sd_factor.csv", ["sensor", "mask", "modulation_lambda_over_D", "mode",
                                                 "sensitivity", "linear_range_rad", "sd_factor_rad"], rows)
    md = out / "sd_factor.md"
    text = (f"Sensitivity s (per photon, photon noise), linear range L (10 % gain error) and "
            f"SD = s L at N = {res.N}, D = {res.D:g} (docs/spec.md section 2.1).\n\n")
    if command:
        text += f"Made by `{command}`.\n\n"
    md.write_text(text + table(res) + "\n")
    from ..plots import sd_factor_figure

    fig = sd_factor_figure(res, out / "sd_factor.png", frequencies(res.D))
    return [csv_path, md, fig]
