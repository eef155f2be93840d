"""PCuReD: pyramid slopes -> Shack-Hartmann-like Fried differences -> CuReD (docs/spec.md
section 5); the derivation of its preprocessing kernel is in :class:`PCuReD`'s docstring.

The C++ core (``cpp/include/fwfs/pcured.hpp``) runs the preprocessing and the CuReD
line integrations with domain decomposition in O(n_a); this module calibrates the taps
(derived from the roof model and scaled, or fitted by least squares on training phases
pushed through the sensor model) and applies the reconstructor frame by frame.
"""

from __future__ import annotations

import time

import numpy as np

from .. import _core
from .._checks import integer, real_array, real_number
from ..mirror import FriedDM
from ..sensor import Sensor
from .base import Reconstructor
from .mvm import check_sensor_and_mirror

__all__ = ["PCuReD", "derived_taps"]


def derived_taps(half_length: int, D: float, modulation: float = 0.0, grid: int = 4096) -> np.ndarray:
    """The roof-model preprocessing kernel (see :class:`PCuReD`), up to its gain.

    In the frequency domain along a chord (f in cycles per pixel), the roof's slope is
    ``sx^ = m(f) phi^`` with ``m(f) = sign(f)`` unmodulated and, for a circular
    modulation of radius r lambda/D (f_m = r/D cycles per pixel),
    ``m(f) = sign(f) (2/pi) arcsin(min(1, |f|/f_m))``; the Fried difference is
    ``2i sin(pi f) phi^``. The kernel is the inverse transform of ``2 sin(pi f) / m(f)``
    sampled at integer offsets (computed on a long grid), truncated to
    ``|t| <= half_length``. Unmodulated it is ``-(4/pi) / (1 - 4 t^2)`` (up to sign),
    the closed form in the class docstring.
    """
    f = np.fft.fftfreq(grid)
    if modulation > 0:
        fm = modulation / D
        m = np.sign(f) * (2 / np.pi) * np.arcsin(np.minimum(1.0, np.abs(f) / fm))
    else:
        m = np.sign(f)
    H = np.zeros(grid)
    nz = m != 0
    H[nz] = 2 * np.sin(np.pi * f[nz]) / m[nz]
    if modulation > 0:
        H[0] = np.pi ** 2 * (modulation / D)       # the limit of 2 sin(pi f)/m(f) at f = 0
    h = np.real(np.fft.ifft(H))
    t = np.arange(-half_length, half_length + 1)
    return h[t % grid]


class PCuReD(Reconstructor):
    """PCuReD: pyramid slopes -> Shack-Hartmann-like Fried differences (row-/column-wise
    taps) -> CuReD with domain decomposition -> mirror commands (``pcured.hpp``).

    The preprocessing kernel. In the linearised roof model (the pyramid seen as two
    crossed roofs, each a Foucault knife edge; Shatokhina 2013), a small phase gives the
    unmodulated x-slope ``sx = g H_x[phi]`` along each pupil chord, ``H_x`` the Hilbert
    transform along x and ``g`` a gain. On the whole line ``H^-1 = -H``, so ``phi = -H sx /
    g``, and the Fried difference at subaperture j, ``phi(j + 1/2) - phi(j - 1/2)`` between
    the corner positions, is ``sum_t h_t sx(j + t)`` with the Hilbert kernel between pixel
    centres and corners, ``1 / (pi (t +- 1/2))``:

        h_t = -(1/(g pi)) (1/(1/2 - t) + 1/(1/2 + t)) = -1 / (g pi (1/4 - t^2)),

    a centre tap of one sign flanked by taps of the other, decaying as 1/t^2. With a
    circular modulation the Hilbert transfer function ``sign(f)`` becomes
    ``sign(f) (2/pi) arcsin(min(1, |f| / f_m))`` (linear below the modulation frequency
    f_m, like a Shack-Hartmann there); :func:`derived_taps` inverts either numerically.
    ``taps="derived"`` uses that kernel truncated to ``|t| <= half_length``, its gain
    ``1/g`` (our slope normalisation fixes it only approximately) fitted as one number. The model
    ignores what the four-sided pyramid adds to two roofs (its cross terms between the
    axes), the chord ends and the leakage between neighbouring pupil images; hence
    ``taps="calibrated"`` (default) keeps the structure — a row kernel for sx, a column
    kernel for sy, ``2 half_length + 1`` taps each — but fits the taps by least squares on
    the sensor model: training phases through the model, frames with photon noise of
    `photons` per pupil pixel (None: noise-free), targets the Fried differences of the
    mirror's fit to each phase. With modulation the response tends to the
    gradient itself (a one-tap kernel); the calibration finds that too. Longer kernels
    capture more of the 1/t^2 tail at 2 multiply-adds per tap per subaperture; the cost
    stays O(n_a).

    training: the calibration's phases [rad]: a (k, N, N) array (e.g. von Karman
    screens; only the pupil's pixels are used), or a count k of von Karman phases of
    `training_rms` [rad] rms drawn here (needs the simulator's phase screens: the
    ``sim`` extra). seed: seeds the drawn phases and the training frames' photon noise.
    reference_frame: the flat frame whose slopes are the reference (measured on the
    instrument, as real systems calibrate); default the model's, ``sensor.intensity(0)``.
    """

    FILE_KIND = "pcured"
    TAPS = ("calibrated", "derived")

    def __init__(self, sensor: Sensor, dm: FriedDM, taps: str = "calibrated",
                 half_length: int = 4, domains: int = 1, training=20,
                 training_rms: float = 0.1, photons: float | None = 1e4, seed: int = 12345,
                 reference_frame=None):
        self._set_up(sensor, dm, taps, half_length, domains, reference_frame)
        if photons is not None:
            photons = real_number("photons", photons, minimum=0.0, strict_minimum=True)
        rng = np.random.default_rng(integer("seed", seed, minimum=0))
        if isinstance(training, (int, np.integer)) and not isinstance(training, bool):
            phases = self._von_karman(integer("training", training, minimum=1),
                                      real_number("training_rms", training_rms, minimum=0.0,
                                                  strict_minimum=True), rng)
        else:
            t = np.asarray(training)
            if t.ndim != 3 or t.shape[0] < 1:
                raise ValueError(f"training: expected a count or a (k, {sensor.N}, {sensor.N}) array "
                                 f"of phases [rad], got shape {t.shape}")
            phases = (real_array(f"training[{i}]", t[i], (sensor.N, sensor.N), np.float64)
                      for i in range(t.shape[0]))
        train = self._training(phases, photons, rng)
        if taps == "calibrated":
            self.taps_x = self._fit_taps(train, axis=1)
            self.taps_y = self._fit_taps(train, axis=0)
        else:
            base = derived_taps(self.half_length, self.n,
                                float(sensor.mask_set.parameters.get("modulation", 0.0)))
            self.taps_x = base * self._gain(train, base, axis=1)
            self.taps_y = base * self._gain(train, base, axis=0)
        self._install()

    def _set_up(self, sensor, dm, taps, half_length, domains, reference_frame=None) -> None:
        check_sensor_and_mirror(sensor, dm)
        if taps not in self.TAPS:
            raise ValueError(f"taps: expected one of {self.TAPS}, got {taps!r}")
        im = sensor.images                       # ValueError when not separated
        rows, cols = im.shape
        if rows != cols or dm.n != rows:
            raise ValueError(f"dm: expected a FriedDM with n = {rows} subapertures on the "
                             f"sensor's grid (one per pupil pixel of the slope maps)")
        self.half_length = integer("half_length", half_length, minimum=0)
        self.domains = integer("domains", domains, minimum=1, maximum=rows)
        self.sensor, self.dm, self.taps_kind = sensor, dm, taps
        self.n = rows
        r0, c0 = im.pupil_corner
        self._valid = (sensor.pupil[r0:r0 + rows, c0:c0 + cols] > 0)
        flat = sensor.intensity(np.zeros((sensor.N,) * 2)) if reference_frame is None else \
            real_array("reference_frame", reference_frame, (sensor.N, sensor.N), sensor.dtype)
        self.calibrated_on = "model" if reference_frame is None else "measured"
        self.reference = [s.astype(np.float64) for s in sensor.slopes(flat)]
        self._grid_index = np.asarray(dm._core.active)

    def _install(self) -> None:
        if self.sensor.backend == "taichi":
            from taichi_kernels.pcured import TaichiPCuReD as core_cls
        else:
            core_cls = _core.PCuReDF32
        self._core = core_cls(self.n, [int(v) for v in self._valid.ravel()],
                              [int(v) for v in self._grid_index], list(self.taps_x),
                              list(self.taps_y), self.domains)

    # ---- calibration --------------------------------------------------------------
    def _slopes(self, frame):
        sx, sy = self.sensor.slopes(frame)
        return sx - self.reference[0], sy - self.reference[1]

    def _fried_differences(self, phase):
        """Fried differences (dx, dy) on the subaperture grid of the mirror's fit."""
        c = np.zeros((self.n + 1) ** 2)
        c[self._grid_index] = self.dm.fit(phase)
        c = c.reshape(self.n + 1, self.n + 1)
        dx = 0.5 * ((c[:-1, 1:] - c[:-1, :-1]) + (c[1:, 1:] - c[1:, :-1]))
        dy = 0.5 * ((c[1:, :-1] - c[:-1, :-1]) + (c[1:, 1:] - c[:-1, 1:]))
        return dx, dy

    def _von_karman(self, count, rms, rng):
        """`count` von Karman phases of `rms` [rad], drawn lazily from `rng` (interleaved
        with the training frames' noise draws, which share the generator)."""
        from .._extras import require

        require("aotools", "sim", "PCuReD's default training phases (or pass training=phases)")
        from ..sim.atmosphere import von_karman_phase

        for _ in range(count):
            yield von_karman_phase(self.sensor.N, self.n, rms=rms, seed=int(rng.integers(1 << 31)))

    def _training(self, phases, photons, rng):
        from ..metrics import add_photon_noise

        on = self.sensor.pupil > 0
        out = []
        for phi in phases:
            phi = phi * on
            frame = self.sensor.intensity(phi).astype(np.float64)
            if photons is not None:
                frame = add_photon_noise(frame, photons, rng)
            out.append((self._slopes(frame), self._fried_differences(phi)))
        return out

    def _design(self, slope, axis):
        """Columns: the slope map shifted by k along `axis`, valid pixels only."""
        L = self.half_length
        v = self._valid
        cols = []
        for k in range(-L, L + 1):
            s = np.zeros_like(slope)
            m = np.zeros_like(v)
            if axis == 1:
                src = slice(max(0, k), self.n + min(0, k))
                dst = slice(max(0, -k), self.n + min(0, -k))
                s[:, dst], m[:, dst] = slope[:, src], v[:, src]
            else:
                src = slice(max(0, k), self.n + min(0, k))
                dst = slice(max(0, -k), self.n + min(0, -k))
                s[dst, :], m[dst, :] = slope[src, :], v[src, :]
            cols.append((s * m)[v])
        return np.stack(cols, axis=1)

    def _fit_taps(self, train, axis):
        A = np.concatenate([self._design(sl[1 - axis], axis) for sl, _ in train])
        b = np.concatenate([d[1 - axis][self._valid] for _, d in train])
        return np.linalg.lstsq(A, b, rcond=None)[0]

    def _gain(self, train, base, axis):
        A = np.concatenate([self._design(sl[1 - axis], axis) @ base for sl, _ in train])
        b = np.concatenate([d[1 - axis][self._valid] for _, d in train])
        return float(A @ b / (A @ A))

    # ---- application ----------------------------------------------------------------
    def reconstruct(self, frame) -> np.ndarray:
        """Mirror commands (float32, actuators) for a frame (N, N)."""
        t0 = time.perf_counter()
        sx, sy = self._slopes(frame)
        out = np.empty(self.dm.actuators, np.float32)
        status = self._core.reconstruct(np.ascontiguousarray(sx, np.float32),
                                        np.ascontiguousarray(sy, np.float32), out)
        self.last_status = "ok" if status is None else status   # the Taichi core has no status
        if self.last_status != "ok":    # fwfs::PCuReDStatus: out untouched, nothing to return
            raise ValueError(f"frame: gives slopes or commands that are not finite (status {status})")
        self.last_timings = {"reconstruction": time.perf_counter() - t0}
        return out

    # ---- persistence ------------------------------------------------------------------
    def _arrays(self) -> dict:
        return dict(taps_x=self.taps_x, taps_y=self.taps_y, reference_x=self.reference[0],
                    reference_y=self.reference[1], taps=self.taps_kind,
                    half_length=self.half_length, domains=self.domains)

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "PCuReD":
        self = cls.__new__(cls)
        self._set_up(sensor, dm, str(z["taps"]), int(z["half_length"]), int(z["domains"]))
        self.reference = [np.asarray(z["reference_x"]), np.asarray(z["reference_y"])]
        self.taps_x, self.taps_y = np.asarray(z["taps_x"]), np.asarray(z["taps_y"])
        self._install()
        return self

    def __repr__(self) -> str:
        return (f"PCuReD(taps={self.taps_kind!r}, half_length={self.half_length}, "
                f"domains={self.domains}, actuators={self.dm.actuators})")
