"""PCuReD: pyramid slopes -> Shack-Hartmann-like Fried differences -> CuReD (docs/spec.md
section 5); the derivation of its preprocessing kernel is in :class:`PCuReD`'s docstring.

The C++ core (``cpp/include/fwfs/pcured.hpp``) runs the preprocessing and the CuReD
line integrations with domain decomposition in O(n_a); this module calibrates the taps
(derived from the roof model and scaled, or fitted by least squares on training phases
pushed through the sensor model) and applies the reconstructor frame by frame. The
row-global preprocessing (``preprocessing="row-global"``, docs/spec.md section 9.2)
replaces the taps by one dense operator per chord, fitted here by ridge least squares
on von Karman phases through the linearised sensor with photon-noise samples, applied
by the same core.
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

    **Row-global preprocessing** (``preprocessing="row-global"``, docs/spec.md 9.2). An
    unmodulated pyramid's response is not local: a local kernel explains about half of
    the Fried differences whatever its taps (5.6), because a chord's slopes carry the
    Hilbert transform of the phase along the *whole* chord, cut at the pupil's edge, plus
    the four-sided pyramid's cross terms, which couple sx and sy and neighbouring chords
    (the cross term is a Hilbert transform along both axes, so it reaches across chords
    too). So each x-chord (subaperture row i) gets its differences ``dx(i, :)`` as a
    dense linear function of the rows ``i - w .. i + w`` of *both* sx and sy, and each
    y-chord (column j) its ``dy(:, j)`` from the columns ``j - w .. j + w`` of both,
    ``w = row_width``. The operators are an MMSE estimate, fitted by ridge least squares
    chord by chord: `training` von Karman phases (default 2000) of `training_rms`
    pushed through the sensor linearised about the flat frame (its derivative, exact,
    then the slopes' own linearisation), plus photon-noise samples of the flat frame at
    `photons` per pupil pixel (None: noise-free operators), targets the Fried differences
    of the mirror's fit; ``row_regularisation`` (relative to the mean diagonal of each
    chord's normal matrix) only conditions the solve, the noise samples regularise.
    Measured (docs/results/pcured_row_global.py, unmodulated, 1e4 photons per pupil
    pixel): at N = 64, D = 16 the noise-tuned MVM 0.074, the taps 0.447 (6x), row-global
    ``w = 0`` 0.123, ``w = 1`` (the default) 0.093 (1.25x), ``w = 2`` 0.083; at N = 128,
    D = 32 the MVM 0.065, ``w = 0`` 0.122, ``w = 1`` 0.085 (1.31x), ``w = 2`` 0.084. Cost
    about ``(8/3) (2w + 1) n^3`` multiply-adds (3.2 M at 74 subapertures for ``w = 1``),
    against the slopes MVM's 38 M and the full-frame MVM's 114 M (bench/bench_pcured.py).
    With a 2 lambda/D modulation (N = 64, D = 16, same phases) it is more accurate too:
    0.143 against the taps' 0.202 and the MVM's 0.131. The taps stay the default all the
    same, because row-global is not better everywhere: its cost grows as ``n^3`` where
    the taps' is ``O(n_a)`` (at 74 subapertures 1.8 ms against 0.1 ms, about two NOPE
    iterations of the ELT frame's budget), it needs thousands of training phases and a
    linearised sensor model where the taps need 20 frames, and with modulation the
    taps' roof model already holds (1.3-1.5x the MVM). `taps` and `half_length` are
    unused with row-global. ``measure`` (a function commands -> (N, N) frame: the
    instrument, as :class:`fwfs_rt.MVM`'s) fits the row-global operators on what a
    real-time computer measures instead of the model's linearisation: push-pull frames of
    `amplitude` [rad] for every active actuator through the mirror (the slope response)
    and the flat frame ``measure(0)`` (the reference, unless `reference_frame` is given,
    and the frame of the noise samples); each training phase enters through the mirror's
    fit of it (docs/spec.md 9.2, "Fit on the instrument"); ``rows_calibrated_on`` says
    which ("measured" or "model"). A row-global PCuReD seeds :class:`fwfs_rt.Pipeline` and its
    calibration file (format version 3) carries the operators packed (:meth:`packed_rows`).
    """

    FILE_KIND = "pcured"
    TAPS = ("calibrated", "derived")
    PREPROCESSING = ("taps", "row-global")

    def __init__(self, sensor: Sensor, dm: FriedDM, taps: str = "calibrated",
                 half_length: int = 4, domains: int = 1, training=None,
                 training_rms: float = 0.1, photons: float | None = 1e4, seed: int = 12345,
                 reference_frame=None, preprocessing: str = "taps", row_width: int = 1,
                 row_regularisation: float = 1e-6, measure=None, amplitude: float = 0.01):
        if preprocessing not in self.PREPROCESSING:
            raise ValueError(f"preprocessing: expected one of {self.PREPROCESSING}, got {preprocessing!r}")
        self.preprocessing = preprocessing
        if measure is not None:
            if not callable(measure):
                raise ValueError("measure: expected a function commands -> (N, N) frame (the instrument)")
            if preprocessing != "row-global":
                raise ValueError("measure: only with preprocessing='row-global' (the taps are fitted on the "
                                 "model; pass the instrument's flat frame as reference_frame)")
            amplitude = real_number("amplitude", amplitude, minimum=0.0, strict_minimum=True)
            if reference_frame is None:
                reference_frame = np.asarray(measure(np.zeros(dm.actuators)), np.float64)
        if training is None:
            training = 2000 if preprocessing == "row-global" else 20
        self._set_up(sensor, dm, taps, half_length, domains, reference_frame)
        self.row_width = integer("row_width", row_width, minimum=0, maximum=self.n - 1)
        self.row_regularisation = real_number("row_regularisation", row_regularisation, minimum=0.0)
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
        if preprocessing == "row-global":
            if isinstance(training, (int, np.integer)):
                pix = self._von_karman_pupil(int(training), float(training_rms), rng)
            else:
                pix = np.asarray([p[self.sensor.pupil > 0] for p in phases])
            self.taps_x = self.taps_y = np.ones(1)
            train = self._linear_training(pix, photons, rng) if measure is None else \
                self._measured_training(pix, photons, rng, measure, amplitude, reference_frame)
            self.rows_calibrated_on = "model" if measure is None else "measured"
            self.wx, self.wy = self._fit_rows(train)
            self._install()
            return
        self.wx = self.wy = None
        self.rows_calibrated_on = None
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
        if self.preprocessing == "row-global":
            self._core.set_row_operators(self.wx, self.wy)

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

    # ---- row-global preprocessing (docs/spec.md 9.2) ------------------------------------
    def _von_karman_pupil(self, count, rms, rng):
        """(count, n_p) von Karman phases on the pupil's pixels: Gaussian with the exact
        piston-free covariance ``-P Dphi P / 2`` (``Dphi`` the von Karman structure
        function between pixel centres, L0 = 25 m on an 8 m pupil as
        :func:`fwfs_rt.sim.atmosphere.von_karman_phase`; ``P`` removes the mean over the
        pupil), each scaled to `rms` over the pupil. Thousands cost one eigendecomposition
        of n_p x n_p and a product (an infinite-screen draw per phase costs ~0.7 s)."""
        from ..sim.atmosphere import von_karman_structure_function

        on = self.sensor.pupil > 0
        yx = np.argwhere(on).astype(np.float64) * (8.0 / self.n)     # [m]
        r = np.sqrt(((yx[:, None, :] - yx[None, :, :]) ** 2).sum(-1))
        Dphi = von_karman_structure_function(r, 0.15, 25.0)
        C = -0.5 * (Dphi - Dphi.mean(0, keepdims=True) - Dphi.mean(1, keepdims=True) + Dphi.mean())
        lam, V = np.linalg.eigh(C)
        L = V * np.sqrt(np.maximum(lam, 0.0))
        phi = rng.standard_normal((count, lam.size)) @ L.T
        phi -= phi.mean(1, keepdims=True)
        return phi * (rms / np.sqrt(np.mean(phi ** 2, axis=1, keepdims=True)))

    def _linear_training(self, phases, photons, rng):
        """(slopes, targets), each (k, 2 n^2): the phases (k, n_p) on the pupil's pixels
        through the sensor linearised about the flat frame, plus one photon-noise sample
        of the flat frame each (photons None: none); the targets the Fried differences
        (dx, dy) of the mirror's fit. Both maps are linear in the phase, so both are
        built once, pixel by pixel (n_p derivative calls and fits), then applied to every
        phase as one product."""
        from ..metrics import add_photon_noise

        N, n = self.sensor.N, self.n
        on = self.sensor.pupil > 0
        index = np.flatnonzero(on.ravel())
        zero = np.zeros((N, N))
        flat = self.sensor.intensity(zero).astype(np.float64)
        geo = self.sensor.geometry_core(np.float64)
        sx, sy = np.empty((n, n)), np.empty((n, n))
        valid = np.concatenate([self._valid.ravel()] * 2)

        def slopes(frame):
            if not geo.slopes(np.ascontiguousarray(frame, np.float64), sx, sy):
                raise ValueError("frame: has no positive flux in the pupil images")
            return np.concatenate([sx.ravel(), sy.ravel()])

        s0 = slopes(flat)
        # the slopes are a ratio of two linear functions of the frame: the central
        # difference is exact up to O(e^2) (relative ~1e-8 here: e dI is ~1e-3 of the
        # flat frame's pupil flux for a unit-radian pixel)
        e = 1e-3
        Js = np.empty((index.size, 2 * n * n))
        F = np.empty((index.size, 2 * n * n))
        h = np.zeros((N, N))
        for j, p in enumerate(index):
            h.flat[p] = 1.0
            dI = self.sensor.derivative(zero, h).astype(np.float64)
            Js[j] = (slopes(flat + e * dI) - slopes(flat - e * dI)) / (2 * e) * valid
            F[j] = np.concatenate([d.ravel() for d in self._fried_differences(h)]) * valid
            h.flat[p] = 0.0
        S, T = phases @ Js, phases @ F
        if photons is not None:
            for k in range(S.shape[0]):
                S[k] += (slopes(add_photon_noise(flat, photons, rng)) - s0) * valid
        return S, T

    def _measured_training(self, phases, photons, rng, measure, amplitude, flat):
        """(slopes, targets) as :meth:`_linear_training`, from what a real-time computer
        has instead of the model's linearisation: the instrument's push-pull interaction
        frames through the mirror (``measure(+-amplitude e_a)`` for every active actuator
        a, the slopes' central difference: the measured slope response ``D`` of each
        actuator) and its flat frame `flat` (the reference, and the frame the photon-noise
        samples are drawn around). A training phase enters through the mirror's fit of it,
        ``c = fit(phi)``: slopes ``c D``, targets the Fried differences of ``c``. What the
        mirror cannot fit is not in the training (the instrument shows the sensor only
        what the mirror makes), as with an MVM calibrated on the instrument."""
        from ..metrics import add_photon_noise

        N, n, na = self.sensor.N, self.n, self.dm.actuators
        on = self.sensor.pupil > 0
        index = np.flatnonzero(on.ravel())
        geo = self.sensor.geometry_core(np.float64)
        sx, sy = np.empty((n, n)), np.empty((n, n))
        valid = np.concatenate([self._valid.ravel()] * 2)

        def slopes(frame):
            if not geo.slopes(np.ascontiguousarray(frame, np.float64), sx, sy):
                raise ValueError("measure: gave a frame without positive flux in the pupil images")
            return np.concatenate([sx.ravel(), sy.ravel()])

        flat = np.asarray(flat, np.float64)
        s0 = slopes(flat)
        Ds = np.empty((na, 2 * n * n))
        Fc = np.empty((na, 2 * n * n))
        c = np.zeros(na)
        grid = np.zeros((n + 1) ** 2)
        for a in range(na):
            c[a] = amplitude
            plus = slopes(np.asarray(measure(c.copy()), np.float64))
            c[a] = -amplitude
            minus = slopes(np.asarray(measure(c.copy()), np.float64))
            c[a] = 0.0
            Ds[a] = (plus - minus) / (2 * amplitude) * valid
            grid[:] = 0.0
            grid[self._grid_index[a]] = 1.0
            g = grid.reshape(n + 1, n + 1)
            dx = 0.5 * ((g[:-1, 1:] - g[:-1, :-1]) + (g[1:, 1:] - g[1:, :-1]))
            dy = 0.5 * ((g[1:, :-1] - g[:-1, :-1]) + (g[1:, 1:] - g[:-1, 1:]))
            Fc[a] = np.concatenate([dx.ravel(), dy.ravel()]) * valid
        # the mirror's fit of each pupil pixel (the fit is linear): (n_p, na)
        fit = np.empty((index.size, na))
        h = np.zeros((N, N))
        for j, p in enumerate(index):
            h.flat[p] = 1.0
            fit[j] = self.dm.fit(h)
            h.flat[p] = 0.0
        C = phases @ fit
        S, T = C @ Ds, C @ Fc
        if photons is not None:
            for k in range(S.shape[0]):
                S[k] += (slopes(add_photon_noise(flat, photons, rng)) - s0) * valid
        self.interaction = Ds
        return S, T

    def _chord_inputs(self, c, axis):
        """Flat indices into (2, n, n) [sx; sy] of chord c's inputs, in the core's (map,
        chord offset, pixel) order, valid pixels only; and their offsets in the band."""
        n, w = self.n, self.row_width
        flat, band = [], []
        for m in range(2):
            for k in range(2 * w + 1):
                cc = c + k - w
                if not 0 <= cc < n:
                    continue
                for u in range(n):
                    i, j = (cc, u) if axis == 0 else (u, cc)
                    if self._valid[i, j]:
                        flat.append(m * n * n + i * n + j)
                        band.append((m * (2 * w + 1) + k) * n + u)
        return np.asarray(flat, np.int64), np.asarray(band, np.int64)

    def _chord_outputs(self, c, axis):
        t = np.flatnonzero(self._valid[c, :] if axis == 0 else self._valid[:, c])
        return t, (c * self.n + t if axis == 0 else t * self.n + c)

    def _fit_rows(self, train):
        """Dense row operators (wx, wy), each (n, n, 2, 2w + 1, n) (the core's layout),
        fitted chord by chord by ridge least squares."""
        S, T = train
        k = S.shape[0]
        n, w = self.n, self.row_width
        T = T.reshape(k, 2, n * n)
        ops = []
        for axis in (0, 1):
            W = np.zeros((n, n, 2 * (2 * w + 1) * n))
            target = T[:, axis].reshape(k, -1)
            for c in range(n):
                t, out = self._chord_outputs(c, axis)
                flat, band = self._chord_inputs(c, axis)
                if t.size == 0 or flat.size == 0:
                    continue
                X, Y = S[:, flat], target[:, out]
                G = X.T @ X
                G[np.diag_indices_from(G)] += self.row_regularisation * np.trace(G) / G.shape[0] + 1e-300
                W[c][np.ix_(t, band)] = np.linalg.solve(G, X.T @ Y).T
            ops.append(np.ascontiguousarray(W.reshape(n, n, 2, 2 * w + 1, n)))
        return ops[0], ops[1]

    def packed_rows(self):
        """(px, py): the row-global operators packed as the core, the pipeline and the
        calibration file take them (``PCuReD::set_row_operators_packed`` in
        ``pcured.hpp``, ROW_X and ROW_Y in docs/calibration_file.md): per chord c = 0 ..
        n-1, its valid outputs in increasing order, each with its valid in-range inputs in
        (map, chord offset, pixel) order; the dense operators' never-read coefficients
        left out. 1-D float64 each."""
        if self.preprocessing != "row-global":
            raise ValueError("packed_rows: needs preprocessing='row-global'")
        out = []
        for axis, W in ((0, self.wx), (1, self.wy)):
            Wf = W.reshape(self.n, self.n, -1)
            parts = []
            for c in range(self.n):
                t, _ = self._chord_outputs(c, axis)
                _, band = self._chord_inputs(c, axis)
                parts.append(Wf[c][np.ix_(t, band)].ravel())
            out.append(np.ascontiguousarray(np.concatenate(parts), np.float64))
        return out[0], out[1]

    def row_differences(self, sx, sy):
        """(dx, dy) of the row-global preprocessing of slope maps (n, n), in NumPy: the
        reference the cores are tested against (zero off the valid subapertures)."""
        if self.preprocessing != "row-global":
            raise ValueError("row_differences: needs preprocessing='row-global'")
        s = np.stack([np.asarray(sx, np.float64), np.asarray(sy, np.float64)]) * self._valid
        s = s.reshape(-1)
        out = [np.zeros(self.n * self.n), np.zeros(self.n * self.n)]
        for axis, W in ((0, self.wx), (1, self.wy)):
            Wf = W.reshape(self.n, self.n, -1)
            for c in range(self.n):
                t, flat_out = self._chord_outputs(c, axis)
                flat, band = self._chord_inputs(c, axis)
                if t.size and flat.size:
                    out[axis][flat_out] = Wf[c][np.ix_(t, band)] @ s[flat]
        return out[0].reshape(self.n, self.n), out[1].reshape(self.n, self.n)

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
        out = dict(taps_x=self.taps_x, taps_y=self.taps_y, reference_x=self.reference[0],
                   reference_y=self.reference[1], taps=self.taps_kind,
                   half_length=self.half_length, domains=self.domains,
                   preprocessing=self.preprocessing)
        if self.preprocessing == "row-global":
            out.update(row_x=self.wx, row_y=self.wy, rows_calibrated_on=self.rows_calibrated_on)
        return out

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "PCuReD":
        self = cls.__new__(cls)
        self._set_up(sensor, dm, str(z["taps"]), int(z["half_length"]), int(z["domains"]))
        # files written before the row-global preprocessing carry taps only
        self.preprocessing = str(z["preprocessing"]) if "preprocessing" in z else "taps"
        if self.preprocessing not in cls.PREPROCESSING:
            raise ValueError(f"preprocessing: expected one of {cls.PREPROCESSING}, got {self.preprocessing!r}")
        self.reference = [np.asarray(z["reference_x"]), np.asarray(z["reference_y"])]
        self.taps_x, self.taps_y = np.asarray(z["taps_x"]), np.asarray(z["taps_y"])
        self.wx = self.wy = self.rows_calibrated_on = None
        if self.preprocessing == "row-global":
            self.rows_calibrated_on = str(z["rows_calibrated_on"]) if "rows_calibrated_on" in z else "model"
            self.wx = np.ascontiguousarray(z["row_x"], np.float64)
            self.wy = np.ascontiguousarray(z["row_y"], np.float64)
            self.row_width = (self.wx.shape[3] - 1) // 2 if self.wx.ndim == 5 else -1
        self._install()
        return self

    def __repr__(self) -> str:
        if self.preprocessing == "row-global":
            return (f"PCuReD(preprocessing='row-global', row_width={self.row_width}, "
                    f"domains={self.domains}, actuators={self.dm.actuators})")
        return (f"PCuReD(taps={self.taps_kind!r}, half_length={self.half_length}, "
                f"domains={self.domains}, actuators={self.dm.actuators})")
