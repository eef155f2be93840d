"""Linear reconstructors: the zonal matrix-vector multiplication (SPEC section 5).

``MVM`` calibrates a push-pull interaction matrix of the mirror's active actuators on a
sensor model, forms the Laplacian-regularised reconstructor
``R = (D^T D + a' L^T L)^-1 D^T`` (``a' = a trace(D^T D) / trace(L^T L)``, `a` the
relative `regularisation`) and applies it in the C++ core as a float matrix-vector
product (``cpp/include/fwfs/mvm.hpp``). Calibration takes 2 sensor evaluations per
actuator; application is real time.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from . import _core
from ._checks import real_array, real_number
from .mirror import FriedDM
from .sensor import Sensor

__all__ = ["MVM", "PCuReD", "NopeReconstructor", "derived_taps"]

SIGNALS = ("full-frame", "slopes")


class MVM:
    """Zonal MVM reconstructor: frame in, mirror commands out.

    sensor: the model the interaction matrix is calibrated on. dm: a :class:`FriedDM` on
    the sensor's grid. regularisation: relative weight `a` of the Laplacian prior.
    signal: ``"full-frame"`` (``s / sum s - reference``) or ``"slopes"`` (pupils-only
    ``[sx, sy]``, separated-image sensors). amplitude: push-pull amplitude [rad].
    """

    def __init__(self, sensor: Sensor, dm: FriedDM, regularisation: float = 1e-2,
                 signal: str = "full-frame", amplitude: float = 0.01, progress: bool = False):
        if not isinstance(sensor, Sensor):
            raise ValueError(f"sensor: expected a fwfs_rt.Sensor, got {type(sensor).__name__}")
        if not isinstance(dm, FriedDM):
            raise ValueError(f"dm: expected a fwfs_rt.FriedDM, got {type(dm).__name__}")
        if dm.pupil.shape != (sensor.N, sensor.N):
            raise ValueError(f"dm: its grid {dm.pupil.shape} must be the sensor's ({sensor.N}, {sensor.N})")
        if signal not in SIGNALS:
            raise ValueError(f"signal: expected one of {SIGNALS}, got {signal!r}")
        self.regularisation = real_number("regularisation", regularisation, minimum=0.0)
        self.amplitude = real_number("amplitude", amplitude, minimum=0.0, strict_minimum=True)
        self.sensor, self.dm, self.signal_kind = sensor, dm, signal
        if signal == "slopes":
            sensor.images  # ValueError when the images are not separated
        self._calib = self._make_core(np.float64)
        self.interaction = self._interaction_matrix(progress)
        self.reference = self.signal(sensor.intensity(np.zeros((sensor.N, sensor.N))))
        self.R = self._solve(self.interaction, self.regularisation)
        self._install()

    # ---- calibration --------------------------------------------------------------
    def signal(self, frame) -> np.ndarray:
        """The raw signal of a frame (float64), as the real-time path computes it."""
        f = real_array("frame", frame, (self.sensor.N, self.sensor.N), np.float64)
        out = np.empty(self._calib.signal_length)
        if not self._calib.signal(f, out):
            raise ValueError("frame: has no positive flux")
        return out

    def _interaction_matrix(self, progress) -> np.ndarray:
        n_act = self.dm.actuators
        D = np.empty((self._calib.signal_length, n_act))
        c = np.zeros(n_act)
        t0 = time.perf_counter()
        for j in range(n_act):
            c[j] = self.amplitude
            plus = self.signal(self.sensor.intensity(self.dm.phase(c)))
            c[j] = -self.amplitude
            minus = self.signal(self.sensor.intensity(self.dm.phase(c)))
            c[j] = 0.0
            D[:, j] = (plus - minus) / (2 * self.amplitude)
            if progress and (j + 1) % max(1, n_act // 10) == 0:
                print(f"interaction matrix: {j + 1}/{n_act} actuators "
                      f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        return D

    def _solve(self, D, a) -> np.ndarray:
        L = self.dm.laplacian()
        DtD, LtL = D.T @ D, L.T @ L
        scale = np.trace(DtD) / np.trace(LtL)
        return np.linalg.solve(DtD + a * scale * LtL, D.T)

    def _make_core(self, dtype):
        """The C++ signal/MVM object in `dtype`, with the sensor's image geometry."""
        geometry = self.sensor.geometry_core(dtype) if self.signal_kind == "slopes" else None
        cls = _core.MvmF32 if dtype == np.float32 else _core.MvmF64
        return cls(self.sensor.N, self.signal_kind, geometry)

    def _install(self):
        self._core = self._make_core(np.float32)
        self._core.set_reconstructor(np.ascontiguousarray(self.R, np.float32),
                                     np.ascontiguousarray(self.reference, np.float32))

    def retune(self, regularisation: float) -> None:
        """A new regularisation with the same interaction matrix (no recalibration)."""
        self.regularisation = real_number("regularisation", regularisation, minimum=0.0)
        self.R = self._solve(self.interaction, self.regularisation)
        self._install()

    def retuned(self, regularisation: float) -> "MVM":
        """A new MVM with another regularisation, sharing this one's interaction matrix."""
        import copy

        new = copy.copy(self)
        new.retune(regularisation)
        return new

    # ---- application ----------------------------------------------------------------
    def reconstruct(self, frame) -> np.ndarray:
        """Mirror commands (float32, actuators) for a frame (N, N). ValueError for a
        frame that is not finite or has no flux."""
        f = np.asarray(frame)
        if f.shape != (self.sensor.N, self.sensor.N) or f.dtype.kind not in "fiu":
            raise ValueError(f"frame: expected a real array of shape {(self.sensor.N,) * 2}")
        f = np.ascontiguousarray(f, np.float32)
        out = np.empty(self.dm.actuators, np.float32)
        if not self._core.reconstruct(f, out):
            raise ValueError("frame: must be finite with positive flux")
        return out

    def phase(self, frame) -> np.ndarray:
        """The mirror phase [rad] of the reconstructed commands, on the sensor's grid."""
        return self.dm.phase(self.reconstruct(frame).astype(self.dm._dtype))

    # ---- persistence ------------------------------------------------------------------
    def save(self, path) -> None:
        """Write the calibrated reconstructor and its parameters to an .npz file."""
        np.savez(path, R=self.R, reference=self.reference, interaction=self.interaction,
                 regularisation=self.regularisation, amplitude=self.amplitude,
                 signal=self.signal_kind, actuators=self.dm.actuators, N=self.sensor.N)

    @classmethod
    def load(cls, path, sensor: Sensor, dm: FriedDM) -> "MVM":
        """A reconstructor saved by :meth:`save`, for the same sensor grid and mirror."""
        with np.load(path, allow_pickle=False) as z:
            if int(z["N"]) != sensor.N or int(z["actuators"]) != dm.actuators:
                raise ValueError(f"path: saved for N={int(z['N'])} and {int(z['actuators'])} "
                                 f"actuators; got N={sensor.N} and {dm.actuators}")
            self = cls.__new__(cls)
            self.sensor, self.dm, self.signal_kind = sensor, dm, str(z["signal"])
            self.regularisation, self.amplitude = float(z["regularisation"]), float(z["amplitude"])
            self.R, self.reference = z["R"], z["reference"]
            self.interaction = z["interaction"]
        self._calib = self._make_core(np.float64)
        self._install()
        return self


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


class PCuReD:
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
    the sensor model: von Karman training phases of `training_rms`, frames with photon
    noise of `photons` per pupil pixel (None: noise-free), targets the Fried differences
    of the mirror's fit to each phase. With modulation the response tends to the
    gradient itself (a one-tap kernel); the calibration finds that too. Longer kernels
    capture more of the 1/t^2 tail at 2 multiply-adds per tap per subaperture; the cost
    stays O(n_a).
    """

    def __init__(self, sensor: Sensor, dm: FriedDM, taps: str = "calibrated",
                 half_length: int = 4, domains: int = 1, training: int = 20,
                 training_rms: float = 0.1, photons: float | None = 1e4, seed: int = 12345):
        from ._checks import integer

        if not isinstance(sensor, Sensor):
            raise ValueError(f"sensor: expected a fwfs_rt.Sensor, got {type(sensor).__name__}")
        if not isinstance(dm, FriedDM):
            raise ValueError(f"dm: expected a fwfs_rt.FriedDM, got {type(dm).__name__}")
        if taps not in ("calibrated", "derived"):
            raise ValueError(f"taps: expected 'calibrated' or 'derived', got {taps!r}")
        im = sensor.images                       # ValueError when not separated
        rows, cols = im.shape
        if rows != cols or dm.n != rows or dm.pupil.shape != (sensor.N, sensor.N):
            raise ValueError(f"dm: expected a FriedDM with n = {rows} subapertures on the "
                             f"sensor's grid (one per pupil pixel of the slope maps)")
        self.half_length = integer("half_length", half_length, minimum=0)
        self.domains = integer("domains", domains, minimum=1, maximum=rows)
        self.sensor, self.dm, self.kind = sensor, dm, taps
        self.n = rows
        r0, c0 = im.pupil_corner
        self._valid = (sensor.pupil[r0:r0 + rows, c0:c0 + cols] > 0)
        self.reference = [s.astype(np.float64) for s in sensor.slopes(sensor.intensity(np.zeros((sensor.N,) * 2)))]
        self._grid_index = np.asarray(dm._core.active)
        rng = np.random.default_rng(seed)
        train = self._training(integer("training", training, minimum=1),
                               real_number("training_rms", training_rms, minimum=0.0, strict_minimum=True),
                               photons, rng)
        if taps == "calibrated":
            self.taps_x = self._fit_taps(train, axis=1)
            self.taps_y = self._fit_taps(train, axis=0)
        else:
            base = derived_taps(self.half_length, self.n,
                                float(sensor.mask_set.parameters.get("modulation", 0.0)))
            self.taps_x = base * self._gain(train, base, axis=1)
            self.taps_y = base * self._gain(train, base, axis=0)
        if sensor.backend == "taichi":
            from taichi_kernels.pcured import TaichiPcured as core_cls
        else:
            core_cls = _core.PcuredF32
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

    def _training(self, count, rms, photons, rng):
        from .atmosphere import von_karman_phase
        from .metrics import add_photon_noise

        N, D = self.sensor.N, self.n
        pupil = self.sensor.pupil
        out = []
        for t in range(count):
            phi = von_karman_phase(N, D, rms=rms, seed=int(rng.integers(1 << 31))) * (pupil > 0)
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
        sx, sy = self._slopes(frame)
        out = np.empty(self.dm.actuators, np.float32)
        self._core.reconstruct(np.ascontiguousarray(sx, np.float32), np.ascontiguousarray(sy, np.float32), out)
        return out

    def phase(self, frame) -> np.ndarray:
        """The mirror phase [rad] of the reconstructed commands, on the sensor's grid."""
        return self.dm.phase(self.reconstruct(frame).astype(self.dm._dtype))


def laplacian_prior(dm: FriedDM, HtH_trace: float, prior: float):
    """``(L^T L, mu')`` of the Laplacian prior of a commands fit on `dm`: the sparse L^T L
    and its weight ``mu' = prior trace(H^T H) / trace(L^T L)``."""
    import scipy.sparse as sp

    L = sp.csr_matrix(dm.laplacian())
    LtL = (L.T @ L).tocsc()
    return LtL, prior * HtH_trace / float(LtL.diagonal().sum())


class WarmRestart:
    """Frame bookkeeping shared by the iterative reconstructors: the warm state, the frame
    count since :meth:`reset`, which start the last frame took, and the timings of the
    parts named in ``PARTS``."""

    PARTS: tuple = ()

    def _init_frames(self, warm_after) -> None:
        from ._checks import integer

        self.warm_after = None if warm_after is None else integer("warm_after", warm_after, minimum=1)
        self.last_status, self.last_iterations = None, 0
        self.reset()
        self.reset_timings()

    def reset(self) -> None:
        """Forget the warm state and restart the frame count (a new loop closing)."""
        self._warm, self._frames, self.last_start = None, 0, None

    def reset_timings(self) -> None:
        """Zero :attr:`timings`: the seconds spent so far in each part."""
        self.timings = dict.fromkeys(self.PARTS, 0.0)

    def _next_frame_is_warm(self) -> bool:
        """Count the frame; True when it starts from the warm state."""
        self._frames += 1
        warm = self.warm_after is not None and self._warm is not None and self._frames > self.warm_after
        self.last_start = "warm" if warm else "seed"
        return warm


class NopeReconstructor(WarmRestart):
    """NOPE seeded by a linear reconstructor, with commands out ("MVM-NOPE",
    "PCuReD-NOPE"; SPEC section 6): frame in, mirror commands out, like the linear ones.

    Per frame: the seed's commands ``c0 = seed.reconstruct(frame)`` give the start phase
    ``phi0 = H c0`` (H the mirror's influence on the model grid); `iterations` NOPE
    iterations from ``phi0`` on the normalised frame give ``phi``; the commands are the
    fit of ``phi`` regularised by a Laplacian prior centred on the seed's commands,

        c = argmin ||H c - phi||^2_P + mu' ||L (c - c0)||^2
          = c0 + (H^T P H + mu' L^T L)^-1 H^T P (phi - phi0),

    P the pupil's pixels, ``mu' = prior trace(H^T P H) / trace(L^T L)`` (plus the mirror's
    own Tikhonov floor, as in :meth:`FriedDM.fit`: with an actuator at every pixel corner
    the waffle mode is invisible at pixel centres). The prior keeps
    the modes that the detector-sampled model gets wrong (where it differs from the real
    optics) near the linear estimate instead of amplifying them; ``prior = 0`` is the
    plain least-squares fit. The system matrix is sparse and factorised once (SuperLU).
    When NOPE stops on a guard (non-finite step, non-finite frame) the seed's commands
    are returned unchanged; :attr:`last_status` tells which.

    Warm restart (`warm_after` = k, paper sec. 3): from the k-th frame after construction
    or :meth:`reset` on, NOPE starts from the previous frame's estimate moved by what the
    mirror did since, ``phi0 = phi_prev - H dc`` (the caller reports each change dc of
    the applied commands with :meth:`mirror_moved`; :func:`fwfs_rt.sim.loop.closed_loop`
    does). The loop-closing transient keeps the seed's start: measured, a warm state
    taken from the first frames of a loop closing on a large residual sits in a wrong
    basin of the non-linear model and carries it on, and the loop diverges (K band, r0 =
    15.7 cm: 3 -> 50 rad in 200 steps), while from a closed loop it is stable. The prior
    stays centred on each frame's seed; a guard drops the warm state. None: never.

    seed: an :class:`MVM` or :class:`PCuReD`; NOPE runs on its sensor model and mirror.
    background: subtracted from frames before NOPE's flux normalisation (the seed sees
    the frame as given). Other arguments as :class:`fwfs_rt.Nope`.
    """

    PARTS = ("seed", "nope", "fit")

    def __init__(self, seed, iterations: int = 5, prior: float = 1e-2, alpha: float = 3.0,
                 step="steepest", bands=None, background: float = 0.0, warm_after: int | None = None):
        import scipy.sparse as sp
        from scipy.sparse.linalg import factorized

        from .nope import Nope

        if not isinstance(seed, (MVM, PCuReD)):
            raise ValueError(f"seed: expected a fwfs_rt.MVM or fwfs_rt.PCuReD, got {type(seed).__name__}")
        self.seed, self.sensor, self.dm = seed, seed.sensor, seed.dm
        self.prior = real_number("prior", prior, minimum=0.0)
        self.background = real_number("background", background, minimum=0.0)
        self.nope = Nope(self.sensor, iterations=iterations, alpha=alpha, step=step, bands=bands)
        self._on = self.dm.pupil > 0             # the rows of the influence matrix
        H = self.dm.influence_matrix()
        HtH = (H.T @ H).tocsc()
        LtL, mu = laplacian_prior(self.dm, float(HtH.diagonal().sum()), self.prior)
        # + the mirror's own Tikhonov floor: with an actuator at every pixel corner the
        # waffle mode is invisible at pixel centres, so H^T P H alone is singular
        eps = max(self.dm.regularisation, 1e-9) * HtH.diagonal().mean()
        self._H = H
        self._solve = factorized((HtH + mu * LtL + eps * sp.identity(H.shape[1], format="csc")).tocsc())
        self._init_frames(warm_after)

    def mirror_moved(self, delta_commands) -> None:
        """The applied commands changed by `delta_commands` since the last frame: move the
        warm state by the mirror's phase of that change."""
        if self._warm is not None:
            d = real_array("delta_commands", delta_commands, (self.dm.actuators,), self.dm._dtype)
            self._warm -= self.dm.phase(d)

    @property
    def iterations(self) -> int:
        return self.nope.iterations

    def reconstruct(self, frame) -> np.ndarray:
        """Mirror commands (float64, actuators) for a frame (N, N)."""
        t0 = time.perf_counter()
        c0 = self.seed.reconstruct(frame).astype(np.float64)
        phi_seed = self.dm.phase(c0)
        t1 = time.perf_counter()
        warm = self._next_frame_is_warm()
        f = np.asarray(frame, dtype=np.float64) - self.background
        res = self.nope.reconstruct(self.nope.normalise(f), phi0=self._warm if warm else phi_seed)
        self.last_status, self.last_iterations = res.status, res.iterations
        t2 = time.perf_counter()
        self._warm = None
        if res.ok:
            phi = res.phase.astype(np.float64)
            if self.warm_after is not None:
                self._warm = phi.copy()
            delta = (phi - phi_seed)[self._on]
            delta -= delta.mean()                   # piston: not sensed, not commanded
            c0 = c0 + self._solve(self._H.T @ delta)
        t3 = time.perf_counter()
        for k, dt in zip(self.timings, (t1 - t0, t2 - t1, t3 - t2)):
            self.timings[k] += dt
        return c0

    def phase(self, frame) -> np.ndarray:
        """The mirror phase [rad] of the commands, on the sensor's grid."""
        return self.dm.phase(self.reconstruct(frame).astype(self.dm._dtype))

    def __repr__(self) -> str:
        return (f"NopeReconstructor(seed={type(self.seed).__name__}, iterations={self.iterations}, "
                f"prior={self.prior:g}, warm_after={self.warm_after})")
