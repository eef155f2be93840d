"""NOPE's iteration count chosen from a stopping-index table and the current seeing
(docs/spec.md section 4.9): ``iterations="auto"`` of :class:`fwfs_rt.Pipeline` and
:class:`fwfs_rt.reconstructors.NopeReconstructor`.

- :class:`StoppingTable`: per condition (sensing band, r0, photon flux) the measured
  closed-loop Strehl of every (iterations, prior) swept (``fwfs-rt sweep stopping``,
  :mod:`fwfs_rt.studies.stopping`), its optimum and its *stopping index*: the fewest
  iterations whose mean Strehl is within the table's tolerance of the best.
  :meth:`StoppingTable.pick` interpolates the stopping index in log r0 between the two
  tabulated r0 around the estimate (clamped at the ends), at the band given and the
  tabulated flux nearest in log.
- :class:`SeeingEstimator`: r0 from data an RTC has, the pseudo-open-loop (POL) phase
  ``phi_pol = H (r_t + a_t)`` (r_t the frame's reconstruction in commands, a_t the
  commands applied while the frame was taken, H the mirror): its piston-removed variance
  over the pupil, averaged over a window of frames, inverted through the von Karman
  variance of the mirror's controllable band, :func:`pol_variance` (a slow rate: one
  estimate per window).
- :class:`AutoIterations`: the two together, as the reconstructors use them.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from ._checks import integer, real_number

__all__ = ["StoppingTable", "SeeingEstimator", "AutoIterations", "pol_variance", "pol_coefficient"]

#: Phase power spectrum constant of Kolmogorov/von Karman turbulence: 0.023 r0^(-5/3).
_PSD = 0.0229


def pol_coefficient(diameter: float, pitch: float, L0: float = 25.0) -> float:
    """K [m^(5/3)] of the piston-removed variance of the mirror-controllable phase over a
    disc of `diameter` [m], ``sigma^2 = K r0^(-5/3)`` (r0 at the phase's wavelength):

        K = int_{|fx|, |fy| < f_c} 0.0229 (f^2 + L0^-2)^(-11/6) [1 - (2 J1(pi D f) / (pi D f))^2] d^2 f,

    f_c = 1 / (2 pitch) the mirror's cut-off (a Fried mirror of that pitch reaches the
    square of spatial frequencies below it); in polar form the angle of radius f inside
    the square is ``2 pi`` for ``f <= f_c`` and ``2 pi - 8 arccos(f_c / f)`` up to
    ``sqrt(2) f_c``."""
    from scipy.special import j1

    D = real_number("diameter", diameter, minimum=0.0, strict_minimum=True)
    d = real_number("pitch", pitch, minimum=0.0, strict_minimum=True)
    L0 = real_number("L0", L0, minimum=0.0, strict_minimum=True)
    fc = 1.0 / (2.0 * d)
    # Gauss-Legendre, 16 nodes on each interval between the union of 384 uniform and 384
    # geometric edges on [0, f_c] and 128 uniform ones up to sqrt(2) f_c: the integrand
    # oscillates with period ~2 / D (f_c D / 2 = n / 4 periods below f_c) and, when L0 is
    # large, behaves as f^(-2/3) near 0 (the geometric edges); with a fine pitch and a
    # long L0 the sum tends to Noll's Kolmogorov 1.03 D^(5/3) (1.007 D^(5/3) at pitch 5 mm,
    # L0 = 1e6 m: the outer scale's correction ~ (D / L0)^(1/3) is what is left)
    edges = np.unique(np.concatenate([np.linspace(0.0, fc, 385), np.geomspace(fc * 1e-7, fc, 384),
                                      np.linspace(fc, math.sqrt(2) * fc, 129)]))
    x16, w16 = np.polynomial.legendre.leggauss(16)
    a, b = edges[:-1, None], edges[1:, None]
    f = (0.5 * (b - a) * x16 + 0.5 * (a + b)).ravel()
    w = (0.5 * (b - a) * w16).ravel()
    x = math.pi * D * f
    airy = (2.0 * j1(x) / x) ** 2
    angle = np.where(f <= fc, 2 * math.pi, 2 * math.pi - 8 * np.arccos(np.minimum(fc / f, 1.0)))
    g = _PSD * (f * f + L0 ** -2) ** (-11 / 6) * (1.0 - airy) * angle * f
    return float(np.sum(w * g))


def pol_variance(r0: float, wavelength: float, diameter: float, pitch: float, L0: float = 25.0) -> float:
    """Expected piston-removed variance [rad^2 at `wavelength`] over the pupil of the
    POL phase for r0 [m at 500 nm]: ``K(D, pitch, L0) r0^(-5/3) (500 nm / wavelength)^2``
    (:func:`pol_coefficient`; r0 scales as wavelength^(6/5))."""
    r0 = real_number("r0", r0, minimum=0.0, strict_minimum=True)
    lam = real_number("wavelength", wavelength, minimum=0.0, strict_minimum=True)
    return pol_coefficient(diameter, pitch, L0) * r0 ** (-5 / 3) * (500e-9 / lam) ** 2


class SeeingEstimator:
    """r0 [m at 500 nm] from pseudo-open-loop commands (see the module docstring).

    dm: the reconstructor's :class:`fwfs_rt.FriedDM` (commands in rad at the sensing
    wavelength). diameter: the telescope's [m]; wavelength: the sensing one [m]; L0: the
    outer scale assumed [m]; window: frames between estimates (the update rate: 1 kHz /
    window); memory: the time constant [frames] of the exponentially weighted mean of the
    frames' variances that each estimate inverts (the POL variance over one aperture is
    dominated by the largest scales, which frozen flow renews every D / v seconds: one
    frame's variance scatters by tens of percent, and the estimate needs seconds of
    frames); r0: the estimate before the first window ends. :meth:`add` takes one
    frame's POL commands and returns True when a window has ended and :attr:`r0` is new."""

    def __init__(self, dm, diameter: float, wavelength: float, L0: float = 25.0, window: int = 100,
                 r0: float = 0.15, memory: int = 2000):
        from .mirror import FriedDM

        if not isinstance(dm, FriedDM):
            raise ValueError(f"dm: expected a fwfs_rt.FriedDM, got {type(dm).__name__}")
        self.dm = dm
        self.diameter = real_number("diameter", diameter, minimum=0.0, strict_minimum=True)
        self.wavelength = real_number("wavelength", wavelength, minimum=0.0, strict_minimum=True)
        self.L0 = real_number("L0", L0, minimum=0.0, strict_minimum=True)
        self.window = integer("window", window, minimum=1)
        self.memory = integer("memory", memory, minimum=1)
        self.initial_r0 = real_number("r0", r0, minimum=0.0, strict_minimum=True)
        self._on = dm.pupil > 0
        # sigma^2 = C r0^(-5/3), C in rad^2 at the sensing wavelength
        self._C = pol_coefficient(self.diameter, self.diameter / dm.n, self.L0) * (500e-9 / self.wavelength) ** 2
        self.reset()

    def reset(self) -> None:
        self.r0, self.estimates = self.initial_r0, []
        self._sum = self._weight = 0.0
        self._count = 0

    def variance(self, commands) -> float:
        """The piston-removed variance over the pupil [rad^2] of the mirror's phase for `commands`."""
        p = self.dm.phase(np.asarray(commands, dtype=self.dm.dtype))[self._on].astype(np.float64)
        return float(np.var(p))

    def r0_from_variance(self, variance: float) -> float:
        """Inverts ``variance = C r0^(-5/3)``."""
        v = real_number("variance", variance, minimum=0.0, strict_minimum=True)
        return float((self._C / v) ** 0.6)

    def add(self, pol_commands) -> bool:
        v = self.variance(pol_commands)
        if not math.isfinite(v):
            return False                        # a bad frame does not enter the estimate
        decay = 1.0 - 1.0 / self.memory
        self._sum = decay * self._sum + v
        self._weight = decay * self._weight + 1.0
        self._count += 1
        if self._count < self.window:
            return False
        self._count = 0
        mean = self._sum / self._weight
        if mean <= 0.0:
            return False
        self.r0 = self.r0_from_variance(mean)
        self.estimates.append(self.r0)
        return True


class StoppingTable:
    """The stopping-index table (see the module docstring): ``rows`` of dicts with keys
    band, r0, photons, iterations, prior, strehl (mean over seeds); `tolerance` [Strehl]:
    the stopping index is the fewest iterations within it of the best (at the best prior)."""

    def __init__(self, rows, tolerance: float = 0.01, meta: dict | None = None):
        self.tolerance = real_number("tolerance", tolerance, minimum=0.0)
        self.rows = []
        for r in rows:
            try:
                row = dict(band=str(r["band"]), r0=float(r["r0"]), photons=float(r["photons"]),
                           iterations=int(r["iterations"]), prior=float(r["prior"]), strehl=float(r["strehl"]))
                for k in ("strehl_min", "strehl_max"):          # the spread over seeds, if given
                    row[k] = float(r.get(k, row["strehl"]))
                self.rows.append(row)
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError("rows: expected dicts with band, r0, photons, iterations, prior and "
                                 f"strehl; got {r!r}") from e
        if not self.rows:
            raise ValueError("rows: expected at least one row")
        self.meta = dict(meta or {})
        self.conditions = self._conditions()

    def _conditions(self) -> list:
        out = []
        keys = sorted({(r["band"], r["photons"], r["r0"]) for r in self.rows})
        for band, photons, r0 in keys:
            mine = [r for r in self.rows if (r["band"], r["photons"], r["r0"]) == (band, photons, r0)]
            best = max(mine, key=lambda r: (r["strehl"], -r["iterations"]))
            ok = [r for r in mine if (r["prior"] == best["prior"] or r["iterations"] == 0)
                  and r["strehl"] >= best["strehl"] - self.tolerance]
            stop = min(ok, key=lambda r: r["iterations"])
            out.append(dict(band=band, photons=photons, r0=r0, best_iterations=best["iterations"],
                            best_prior=best["prior"], best_strehl=best["strehl"],
                            stopping_iterations=stop["iterations"], stopping_strehl=stop["strehl"],
                            prior=best["prior"]))
        return out

    @property
    def bands(self) -> tuple:
        return tuple(sorted({c["band"] for c in self.conditions}))

    def pick(self, band: str, r0: float, photons: float) -> tuple:
        """(iterations, prior) for the conditions: the stopping index interpolated in log r0
        (rounded to the nearest integer; clamped outside the table's r0), at `band` and the
        tabulated flux nearest to `photons` in log; the prior of the nearest tabulated r0."""
        if band not in self.bands:
            raise ValueError(f"band: expected one of the table's bands {self.bands}, got {band!r}")
        r0 = real_number("r0", r0, minimum=0.0, strict_minimum=True)
        photons = real_number("photons", photons, minimum=0.0, strict_minimum=True)
        mine = [c for c in self.conditions if c["band"] == band]
        flux = min({c["photons"] for c in mine}, key=lambda p: (abs(math.log(p / photons)), p))
        row = sorted((c for c in mine if c["photons"] == flux), key=lambda c: c["r0"])
        x = [math.log(c["r0"]) for c in row]
        y = [c["stopping_iterations"] for c in row]
        k = float(np.interp(math.log(r0), x, y))
        nearest = min(row, key=lambda c: abs(math.log(c["r0"] / r0)))
        return int(math.floor(k + 0.5)), nearest["prior"]

    # ---- files ------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {"tolerance": self.tolerance, "meta": self.meta, "conditions": self.conditions, "rows": self.rows}

    def save(self, path) -> None:
        pathlib.Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path) -> "StoppingTable":
        """A table written by :meth:`save` (``stopping.json`` of ``fwfs-rt sweep stopping``)."""
        try:
            d = json.loads(pathlib.Path(path).read_text())
            return cls(d["rows"], tolerance=d["tolerance"], meta=d.get("meta"))
        except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
            raise ValueError(f"path: cannot read a stopping table from {str(path)!r}: {e}") from e

    def __repr__(self) -> str:
        return f"StoppingTable({len(self.conditions)} conditions, bands {self.bands}, tolerance {self.tolerance:g})"


class AutoIterations:
    """``iterations="auto"``: a :class:`SeeingEstimator` fed with each frame's POL
    commands and a :class:`StoppingTable` that gives the count and prior when the
    estimate is renewed (once per window).

    table: a :class:`StoppingTable` (or the path of its JSON). band: the sensing band's
    name in the table; photons: the flux now [photons per pupil pixel and frame]
    (:meth:`set_photons` when it changes); the other arguments as :class:`SeeingEstimator`
    (`diameter` [m] the telescope's, `wavelength` the sensing one)."""

    def __init__(self, table, band: str, photons: float, dm, diameter: float, wavelength: float,
                 L0: float = 25.0, window: int = 100, r0: float = 0.15, memory: int = 2000):
        if isinstance(table, (str, pathlib.Path)):
            table = StoppingTable.load(table)
        if not isinstance(table, StoppingTable):
            raise ValueError(f"table: expected a StoppingTable or the path of its JSON, got {type(table).__name__}")
        if band not in table.bands:
            raise ValueError(f"band: expected one of the table's bands {table.bands}, got {band!r}")
        self.table, self.band = table, band
        self.photons = real_number("photons", photons, minimum=0.0, strict_minimum=True)
        self.seeing = SeeingEstimator(dm, diameter, wavelength, L0=L0, window=window, r0=r0, memory=memory)
        self.history: list = []

    def set_photons(self, photons: float) -> None:
        self.photons = real_number("photons", photons, minimum=0.0, strict_minimum=True)

    def choice(self) -> tuple:
        """(iterations, prior) for the current estimate."""
        return self.table.pick(self.band, self.seeing.r0, self.photons)

    def reset(self) -> None:
        self.seeing.reset()
        self.history = []

    def observe(self, reconstruction, applied):
        """One frame: `reconstruction` (its commands) + `applied` (the commands on the mirror
        while it was taken) = the POL commands. Returns the new (iterations, prior) when the
        estimate was renewed, else None."""
        pol = np.asarray(reconstruction, dtype=np.float64) + np.asarray(applied, dtype=np.float64)
        if not self.seeing.add(pol):
            return None
        k, p = self.choice()
        self.history.append(dict(r0=self.seeing.r0, iterations=k, prior=p))
        return k, p
