"""The atmosphere (docs/spec.md section 6): von Karman phase screens and a multi-layer
frozen-flow atmosphere, on top of the maintained phase-screen library aotools (the
``sim`` extra).

:func:`von_karman_phase` draws one piston-free screen on a detector-sampled grid (the
demo, the studies, calibration phases). :class:`FrozenFlowAtmosphere` is the closed
loop's: each layer is an infinite phase screen from aotools (``PhaseScreenKolmogorov``, whose
statistics follow the von Karman structure function with outer scale L0; docs/spec.md section
6 measured it within -7..+12 % of theory) generated at 500 nm with the layer's Fried
parameter ``r0_i = r0 f_i^(-3/5)`` (the fractions f_i of the turbulence add up in
r0^(-5/3)). A layer moving at speed v [m/s] in direction theta [deg, counter-clockwise
from +x, x = columns, y = rows] is sampled in a frame rotated so that its motion runs
along the screen's own axis: whole pixels of motion are new screen rows (aotools'
``add_row``), the remaining fraction a bilinear sub-pixel shift (gathers at indices
fixed at construction: only the fraction along the motion changes with time). Phases are returned [rad] at the requested wavelength, scaled by
500 nm / lambda.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._checks import integer, real_number
from .._extras import require
from ..pupil import disc_pupil

__all__ = ["Layer", "FrozenFlowAtmosphere", "SCREENS", "von_karman_structure_function", "von_karman_phase"]

#: The frozen-flow layers' screens: aotools' infinite screens (new rows drawn as the
#: layer moves; the default) or one FFT screen with subharmonics per layer, made once
#: long enough for the atmosphere's `duration` and translated (fast at 800^2-1200^2).
SCREENS = ("infinite", "fft")


def _fft_screen(size: int, pixel_scale: float, r0: float, L0: float, seed: int) -> np.ndarray:
    """One square FFT phase screen with subharmonics (aotools' ``ft_sh_phase_screen``,
    Schmidt 2010: the FFT screen of `size` pixels plus three levels of 3 x 3 subharmonics
    for the scales beyond it), [rad at the wavelength of r0]; no inner scale."""
    require("aotools", "sim", "the atmosphere (fwfs_rt.sim.atmosphere)")
    from aotools.turbulence.phasescreen import ft_sh_phase_screen

    # l0 -> 0: the inner-scale factor exp(-(f/fm)^2), fm = 5.92 / (2 pi l0), is 1 to
    # rounding at every sampled frequency (f <= 1 / (2 pixel_scale))
    scr = ft_sh_phase_screen(r0, size, pixel_scale, L0, 1e-9, seed=seed)
    return np.ascontiguousarray(scr, dtype=np.float64)


def _phase_screen_class():
    """aotools' infinite screen, whose statistics follow the von Karman structure function
    with outer scale L0 (measured within -7..+12 % of theory; tests/test_atmosphere.py).
    Imported on first use: aotools pulls in numba (about a second), which the core does
    not need; it emits no warnings (checked with aotools 1.0.8)."""
    require("aotools", "sim", "the atmosphere (fwfs_rt.sim.atmosphere)")
    from aotools.turbulence.infinitephasescreen import PhaseScreenKolmogorov

    return PhaseScreenKolmogorov


@dataclass(frozen=True)
class Layer:
    """One turbulent layer: fraction of the turbulence (of r0^(-5/3)), wind speed [m/s],
    wind direction [deg]."""

    fraction: float = 1.0
    speed: float = 10.0
    direction: float = 0.0


def von_karman_structure_function(r, r0: float, L0: float) -> np.ndarray:
    """Phase structure function of von Karman turbulence [rad^2] at separations r [m]:
    ``D(r) = A (L0/r0)^(5/3) [2^(-1/6) Gamma(5/6) - z^(5/6) K_(5/6)(z)]``, z = 2 pi r/L0,
    A fixed so that D -> 6.88 (r/r0)^(5/3) for r << L0 (Kolmogorov)."""
    from scipy.special import gamma, kv

    r = np.asarray(r, dtype=np.float64)
    nu = 5.0 / 6.0
    small = 2 ** (-nu - 1) * abs(gamma(-nu)) * (2 * np.pi) ** (5 / 3)   # bracket ~ small * (r/L0)^(5/3)
    A = 6.883877 / small
    z = 2 * np.pi * np.maximum(r, 1e-12) / L0
    bracket = 2 ** (nu - 1) * gamma(nu) - z ** nu * kv(nu, z)
    return np.where(r > 0, A * (L0 / r0) ** (5 / 3) * bracket, 0.0)


class FrozenFlowAtmosphere:
    """Frozen-flow layers over an M x M grid of `pixel_scale` [m/pixel].

    r0: Fried parameter at 500 nm [m]; L0: outer scale [m]; layers: :class:`Layer` list
    (fractions normalised to 1); dt: time step [s]; seed: the layers' seeds derive from it.
    screens: ``"infinite"`` (aotools' infinite screens, the default) or ``"fft"`` (one
    static FFT screen with subharmonics per layer, long enough for the layers to move
    for `duration` seconds, default 1 s; a step beyond is refused; docs/spec.md 6.2).
    ``phase(wavelength)`` the current phase [rad]; ``step()`` advances dt.
    """

    def __init__(self, M: int, pixel_scale: float, r0: float, L0: float = 25.0, layers=None,
                 dt: float = 1e-3, seed: int = 0, screens: str = "infinite", duration: float | None = None):
        if screens not in SCREENS:
            raise ValueError(f"screens: expected one of {SCREENS}, got {screens!r}")
        self.screens = screens
        if screens == "fft":
            self.duration = real_number("duration", 1.0 if duration is None else duration, minimum=0.0,
                                        strict_minimum=True)
        elif duration is not None:
            raise ValueError("duration: only the 'fft' screens have a length; expected None")
        else:
            self.duration = None
        PhaseScreenKolmogorov = _phase_screen_class() if screens == "infinite" else None
        self.M = integer("M", M, minimum=2)
        self.pixel_scale = real_number("pixel_scale", pixel_scale, minimum=0.0, strict_minimum=True)
        self.r0 = real_number("r0", r0, minimum=0.0, strict_minimum=True)
        self.L0 = real_number("L0", L0, minimum=0.0, strict_minimum=True)
        self.dt = real_number("dt", dt, minimum=0.0, strict_minimum=True)
        layers = [Layer()] if layers is None else list(layers)
        if not layers or not all(isinstance(la, Layer) for la in layers):
            raise ValueError("layers: expected a non-empty list of fwfs_rt.sim.atmosphere.Layer")
        total = sum(real_number("layers: fraction", la.fraction, minimum=0.0, strict_minimum=True)
                    for la in layers)
        for la in layers:
            real_number("layers: speed", la.speed, minimum=0.0)
            real_number("layers: direction", la.direction)
        self.layers = [Layer(la.fraction / total, la.speed, la.direction) for la in layers]
        self.size = int(math.ceil(self.M * math.sqrt(2))) + 6   # covers the rotated grid
        rng = np.random.default_rng(integer("seed", seed, minimum=0))
        self._screens, self._shift, self._coords = [], [], []
        self._offset, self._travel, self._stride = [], [], []
        c = (self.M - 1) / 2
        yy, xx = np.mgrid[:self.M, :self.M] - c
        for la in self.layers:
            r0_i = self.r0 * la.fraction ** (-3 / 5)
            layer_seed = int(rng.integers(2 ** 31))
            if screens == "infinite":
                self._screens.append(PhaseScreenKolmogorov(self.size, self.pixel_scale, r0_i, self.L0,
                                                           random_seed=layer_seed))
                travel, stride = 0, self.size
            else:
                # whole pixels the layer moves in `duration` (and one for the sub-pixel
                # read): the grid starts `travel` rows into the screen and moves to row 0
                travel = int(math.ceil(la.speed * self.duration / self.pixel_scale)) + 1
                from .loop import fft_size

                stride = fft_size(self.size + travel)
                self._screens.append(_fft_screen(stride, self.pixel_scale, r0_i, self.L0, layer_seed))
            self._offset.append(0)
            self._travel.append(travel)
            self._stride.append(stride)
            t = math.radians(la.direction)
            d, e = (math.cos(t), math.sin(t)), (-math.sin(t), math.cos(t))
            # screen centre with the grid centre's fraction: an unrotated layer then reads
            # whole screen pixels (no interpolation) until it moves by a fraction
            cs = (self.size - 1) // 2 + (c - math.floor(c))
            u = cs + xx * d[0] + yy * d[1]      # along the motion: the screen's rows
            v = cs + xx * e[0] + yy * e[1]
            # bilinear sampling at (u - s, v), s in [0, 1): the integer and fractional
            # parts of u and v are fixed; the shift only moves u's fraction (see phase())
            iu, iv = np.floor(u).astype(np.intp), np.floor(v).astype(np.intp)
            if iu.min() < 1 or iv.min() < 0 or iu.max() + 1 >= self.size or iv.max() + 1 >= self.size:
                raise AssertionError("rotated grid outside the screen")   # size covers it
            self._coords.append(((iu + travel) * stride + iv, u - iu, v - iv))
            self._shift.append(0.0)
        self.time = 0.0
        self._strength = 1.0

    def copy(self, r0: float | None = None) -> "FrozenFlowAtmosphere":
        """An independent copy in the same state; with `r0` [m at 500 nm], the same
        realisation at that turbulence strength: at fixed L0 the von Karman covariance is
        proportional to r0^(-5/3), so the phase scales by (r0_self / r0)^(5/6) exactly.
        (Paired runs at several r0 then share one set of screens, made once.)"""
        import copy

        if self.screens == "fft":       # the screens are read only: shared
            new = copy.copy(self)
            new._shift, new._offset = list(self._shift), list(self._offset)
        else:
            new = copy.deepcopy(self)
        if r0 is not None:
            r0 = real_number("r0", r0, minimum=0.0, strict_minimum=True)
            new._strength = self._strength * (self.r0 / r0) ** (5 / 6)
            new.r0 = r0
        return new

    def step(self) -> None:
        """Advance the layers by dt (whole pixels as new screen rows, the rest sub-pixel)."""
        moves = []
        for i, la in enumerate(self.layers):
            s, whole = self._shift[i] + la.speed * self.dt / self.pixel_scale, 0
            while s >= 1.0:
                whole += 1
                s -= 1.0
            moves.append((whole, s))
            if self.screens == "fft" and self._offset[i] + whole >= self._travel[i]:
                # checked for every layer before any moves: a refused step changes nothing
                raise ValueError(f"duration: the layers would move past their screens, made for "
                                 f"{self.duration:g} s (at {self.time + self.dt:g} s); expected an "
                                 f"atmosphere made with a longer duration")
        for i, (whole, s) in enumerate(moves):
            if self.screens == "infinite":
                for _ in range(whole):
                    self._screens[i].add_row()
            else:
                self._offset[i] += whole
            self._shift[i] = s
        self.time += self.dt

    def phase(self, wavelength: float = 500e-9) -> np.ndarray:
        """The phase [rad] at `wavelength` [m] on the M x M grid, all layers summed."""
        lam = real_number("wavelength", wavelength, minimum=0.0, strict_minimum=True)
        out = np.zeros((self.M, self.M))
        for screen, (flat, fu, fv), s, o, n in zip(self._screens, self._coords, self._shift, self._offset,
                                                   self._stride):
            # content moves +u by one row per add_row (or per row of offset o): the
            # sub-pixel part reads at u - s, i.e. row iu - 1 + (fu - s + 1) where fu < s,
            # else row iu + (fu - s)
            x = fu - s
            back = x < 0
            x = x + back
            base = flat - (back + o) * n
            scr = (np.ascontiguousarray(screen.scrn) if self.screens == "infinite" else screen).ravel()
            top = (1 - fv) * scr.take(base) + fv * scr.take(base + 1)
            bottom = (1 - fv) * scr.take(base + n) + fv * scr.take(base + n + 1)
            out += (1 - x) * top + x * bottom
        return out * (self._strength * 500e-9 / lam)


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

    screen = _phase_screen_class()(N, telescope_diameter / D, r0, L0, random_seed=seed)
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
