"""The MVM with modal optical-gain compensation (docs/spec.md section 9.1): ``mvm-og``.

The pyramid's sensitivity to a mode falls under residual turbulence: a mode of amplitude
``x`` reads as ``t_i g_i x`` where ``t_i`` is the calibrated MVM's modal response (about
1) and ``g_i <= 1`` the mode's optical gain, so the loop's effective modal gain is the
integrator's times ``g_i`` and the loop under-corrects. The compensated reconstructor
divides each mode by its estimated optical gain:

    R_og = B diag(1 / g) B^-1 R,

``R`` the calibrated MVM, ``B`` the mirror's modes from low to high spatial frequency
(:func:`modal_basis`: the generalised eigenvectors of the actuator Laplacian's ``L^T L``
against the Gram matrix of the actuators' phases on the pupil, so that each mode has
unit pupil-rms phase; the convolutional model of the pyramid makes its optical gain
mostly a function of spatial frequency).

Estimation: probes with lock-in demodulation in closed loop (the dithering approach of
real pyramid systems, written here from its principle). `probes` modes spread
log-uniformly over the mode ranks (tip/tilt first, then up to 80 % of the modes the
pupil sees) are each driven by a sinusoid added to the mirror commands after the
integrator (the probe is not integrated), at its own frequency ``n_p / W`` cycles per
frame (``n_p`` distinct integers: whole periods in the window of ``W`` frames, so that
the probes, the turbulence's slow drift and each other are orthogonal over a window).
Over each window the estimator accumulates the Fourier coefficients at ``n_p / W`` of
the probed mode's raw reconstruction ``y_p(t) = (B^-1 R s_t)_p`` and of the mode's
*applied* command ``m_p(t) = (B^-1 c_applied(t))_p`` (the commands on the mirror when
frame t was taken, probe included). Linearised, ``y = t_p g_p (phi - m) + noise``, and in
closed loop ``m = probe + K y`` (K the integrator and delay); the probe is the
instrument: at the probe's frequency ``Y = -t_p g_p P / (1 + t_p g_p K)`` and ``M = P / (1 +
t_p g_p K)``, so

    g_p = -Re(Y(w_p) / M(w_p)) / t_p

exactly, whatever the loop's gain and delay, the turbulence and the noise entering only
as estimation noise. Both series are first differenced (the same filter on y and m:
their ratio is unchanged, the turbulence's slow drift is suppressed) and Hann-weighted
over the window (the probes sit at least 2 bins apart, so they stay orthogonal) (uncorrelated with the probe; relative error about ``|Phi(w)| /
|M(w)|``, which falls as ``1 / (a sqrt(W))`` for a probe of amplitude a). Between the
probed modes the gains are interpolated linearly in log(rank); below the first and above
the last they are held. The update rate: one estimate per window, every ``W`` frames
(default 100 frames: 10 Hz at 1 kHz; a window needs W + 1 frames, its first one only
starting the differences); the first replaces the calibration's gains of 1,
later ones are averaged geometrically with weight `smoothing` (``g <- g^(1-b) g_new^b``).
Estimates are clipped to [0.25, 2] (the compensation amplifies a mode by 4 at most):
measured in R band at r0 = 9.7 cm (tuning seed 0, gain 0.45, 250 steps), a clip at 0.05
let the lowest modes' estimates (0.05-0.1, taken in the loop's non-linear regime) drive
the loop unstable, Strehl 0.14, against 0.61 with the clip at 0.25. The compensated matrix is installed in the float32 core between frames
(one matrix per update; the real-time path is the MVM's).

Probe cost: each probe adds ``a^2 / 2`` [rad^2 at the sensing wavelength] of residual
variance (``a`` the probe's pupil-rms amplitude at its peak).
"""

from __future__ import annotations

import copy
import time

import numpy as np

from .._checks import integer, real_number
from .base import Reconstructor
from .mvm import MVM

__all__ = ["ModalGainEstimator", "OGMVM", "modal_basis", "probe_cycles"]

def probe_cycles(window: int, probes: int) -> tuple:
    """The default probe frequencies [cycles per window]: the first `probes` primes from
    ``ceil(0.11 W)`` on (from 110 Hz at 1 kHz, above the loop's correction bandwidth; at
    least 2 bins apart: orthogonal under the Hann weighting, and no one a harmonic of
    another); ValueError if the window is too short for them (below the window's Nyquist)."""
    cycles, n = [], max(3, int(np.ceil(0.11 * window)))
    while len(cycles) < probes:
        if all(n % d for d in range(2, int(n ** 0.5) + 1)):
            cycles.append(n)
        n += 1
    if 2 * cycles[-1] >= window:
        raise ValueError(f"window: {window} frames are too few for {probes} probes at the primes from "
                         f"0.11 cycles per frame on; expected at least {2 * cycles[-1] + 1}")
    return tuple(cycles)


def modal_basis(dm) -> tuple[np.ndarray, np.ndarray, int]:
    """(B, B_inv, visible): the mirror's modes from low to high spatial frequency, as the
    generalised eigenvectors of ``L^T L v = lambda G v`` (L the actuator Laplacian, G the
    Gram matrix of the actuators' phases on the pupil, plus a ridge of 1e-6 of its mean
    diagonal), so that each mode has unit pupil-rms phase; `B_inv` its inverse
    (``B^T G_ridge``); `visible` the number of modes with pupil-rms at least 1/2 (the
    rest live outside the pupil or in the Fried geometry's unseen waffle)."""
    import scipy.linalg

    on = dm.pupil > 0
    n = dm.actuators
    H = np.stack([dm.phase(np.eye(1, n, j).ravel())[on] for j in range(n)], axis=1)
    G = H.T @ H / on.sum()
    Gr = G + 1e-6 * np.trace(G) / n * np.eye(n)
    L = dm.laplacian()
    _, B = scipy.linalg.eigh(L.T @ L, Gr)
    rms = np.sqrt(np.einsum("ij,ij->j", B, G @ B))
    return B, B.T @ Gr, int(np.sum(rms >= 0.5))


class ModalGainEstimator:
    """Lock-in estimator of modal gains from closed-loop telemetry (see the module
    docstring): ``add(t, y, m)`` per frame (t the frame's index, y the probed modes' raw
    reconstructions, m their applied commands); it returns the estimated gains
    ``-Re(Y/M) / response`` when a window of `window` frames closes, else None.

    cycles: the probes' frequencies, whole cycles per window (distinct integers in
    [1, window/2)). response: the calibrated modal responses ``t_p`` (default 1)."""

    def __init__(self, cycles, window: int, response=None, clip=(0.25, 2.0)):
        self.window = integer("window", window, minimum=4)
        c = np.asarray(cycles, dtype=np.int64)
        if c.ndim != 1 or c.size < 1 or len(set(c.tolist())) != c.size or c.min() < 1 \
                or 2 * c.max() >= self.window:
            raise ValueError(f"cycles: expected distinct integers in [1, {self.window // 2}) (cycles per "
                             f"window), got {list(cycles)}")
        self.cycles = c
        self.response = np.ones(c.size) if response is None else np.asarray(response, dtype=np.float64)
        if self.response.shape != c.shape or not np.all(np.isfinite(self.response)) or np.any(self.response == 0):
            raise ValueError(f"response: expected {c.size} finite non-zero modal responses")
        self.clip = clip
        self.reset()

    def reset(self) -> None:
        self._zy = np.zeros(self.cycles.size, complex)
        self._zm = np.zeros(self.cycles.size, complex)
        self._count = 0
        self._last = None

    def add(self, t: int, y, m):
        y, m = np.asarray(y, dtype=np.float64), np.asarray(m, dtype=np.float64)
        last, self._last = self._last, (y, m)
        if last is None:                 # the first sample of a window only starts the differences
            return None
        # first differences (the same filter on y and m: their ratio at the probe's
        # frequency is unchanged, the turbulence's slow drift is suppressed) under a Hann
        # window over the window's W differences (leakage from the drift falls further)
        k = self._count
        w = 0.5 - 0.5 * np.cos(2 * np.pi * (k + 0.5) / self.window)
        e = w * np.exp(-2j * np.pi * self.cycles * t / self.window)
        self._zy += (y - last[0]) * e
        self._zm += (m - last[1]) * e
        self._count += 1
        if self._count < self.window:
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            g = -np.real(self._zy / self._zm) / self.response
        g = np.where(np.isfinite(g), g, 1.0)
        self.reset()
        self._last = (y, m)
        return np.clip(g, *self.clip)


class OGMVM(Reconstructor):
    """An MVM with modal optical-gain compensation by probes (see the module docstring).

    mvm: the calibrated :class:`MVM` (on the instrument, as real systems calibrate).
    probes: how many modes are probed (spread log-uniformly over the mode ranks).
    amplitude: each probe's peak, as the pupil-rms phase of its mode [rad at the sensing
    wavelength]. window: frames per estimate (the update period). smoothing: the
    weight of a new estimate after the first. cycles: the probes' frequencies [cycles per
    window] (default :func:`probe_cycles`).

    The loop that runs it adds :meth:`probe` to the commands it sends after its
    integrator, and passes the commands applied when each frame was taken to
    :meth:`reconstruct` (``applied=``); :func:`fwfs_rt.sim.loop.closed_loop` does both.
    """

    FILE_KIND = "mvm-og"

    def __init__(self, mvm: MVM, probes: int = 6, amplitude: float = 0.05, window: int = 100,
                 smoothing: float = 0.5, cycles=None):
        if not isinstance(mvm, MVM):
            raise ValueError(f"mvm: expected a calibrated fwfs_rt.MVM, got {type(mvm).__name__}")
        self.mvm, self.sensor, self.dm = mvm, mvm.sensor, mvm.dm
        self.amplitude = real_number("amplitude", amplitude, minimum=0.0)
        self.smoothing = real_number("smoothing", smoothing, minimum=0.0, maximum=1.0, strict_minimum=True)
        window = integer("window", window, minimum=4)
        n_probes = integer("probes", probes, minimum=1, maximum=16)
        cycles = probe_cycles(window, n_probes) if cycles is None else tuple(cycles)
        if len(cycles) != n_probes:
            raise ValueError(f"cycles: expected {n_probes} frequencies (one per probe), got {len(cycles)}")
        self.B, self.B_inv, visible = modal_basis(self.dm)
        n = self.B.shape[1]
        top = max(2, int(0.8 * visible))
        # skip mode 0 (the mirror's piston, which the sensor does not see)
        ranks = np.unique(np.round(np.geomspace(1, top, n_probes)).astype(int))
        free = [r for r in range(1, n) if r not in set(ranks.tolist())]
        ranks = np.sort(np.concatenate([ranks, free[:n_probes - ranks.size]])).astype(int)
        self.ranks = ranks
        on = self.dm.pupil > 0
        self._probe_rms = np.array([np.sqrt(np.mean(self.dm.phase(self.B[:, r])[on] ** 2)) for r in ranks])
        # calibrated modal responses t_p = (B^-1 R D B)_pp of the probed modes
        RD = mvm.R @ mvm.interaction
        self.response = np.array([self.B_inv[r] @ RD @ self.B[:, r] for r in ranks])
        self.estimator = ModalGainEstimator(cycles, window, self.response)
        self._core_mvm = copy.copy(mvm)
        self._log_rank = np.log(np.arange(1, n + 1))
        self.reset()

    # ---- gains --------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the calibration's gains (all 1) and a fresh estimate."""
        self.gains = np.ones(self.B.shape[1])
        self.probed_gains = np.ones(self.ranks.size)
        self.updates = []               # (frame index, the probed modes' gains) per update
        self.estimator.reset()
        self._t = 0
        self._install()

    def set_gains(self, probed) -> None:
        """Install the gains of the probed modes (interpolated to every mode)."""
        g = np.asarray(probed, dtype=np.float64)
        if g.shape != self.ranks.shape or not np.all(np.isfinite(g)) or np.any(g <= 0):
            raise ValueError(f"probed: expected {self.ranks.size} positive finite gains")
        self.probed_gains = g
        full = np.interp(self._log_rank[1:], self._log_rank[self.ranks], g)
        self.gains = np.concatenate([[1.0], full])
        self._install()

    def _install(self) -> None:
        self._core_mvm.R = (self.B * (1.0 / self.gains)) @ (self.B_inv @ self.mvm.R)
        self._core_mvm._install()

    # ---- the loop's side ------------------------------------------------------------
    def probe(self) -> np.ndarray:
        """The probe commands to add to this frame's sent commands (then the next frame)."""
        t = self._t
        self._t += 1
        if self.amplitude == 0:
            return np.zeros(self.dm.actuators)
        w = 2 * np.pi * self.estimator.cycles / self.estimator.window
        coef = self.amplitude / self._probe_rms * np.sin(w * (t % self.estimator.window))
        return self.B[:, self.ranks] @ coef

    def reconstruct(self, frame, applied=None) -> np.ndarray:
        """Compensated commands for a frame; `applied` (the commands on the mirror when
        the frame was taken) feeds the estimator."""
        t0 = time.perf_counter()
        r = self._core_mvm.reconstruct(frame)
        if applied is not None:
            Bi = self.B_inv[self.ranks]
            y = self.gains[self.ranks] * (Bi @ r.astype(np.float64))   # the raw MVM's modes
            m = Bi @ np.asarray(applied, dtype=np.float64)
            est = self.estimator.add(self._t, y, m)
            if est is not None:
                if self.updates:
                    b = self.smoothing
                    est = self.probed_gains ** (1 - b) * est ** b
                self.updates.append((self._t, est.tolist()))
                self.set_gains(est)
        self.last_status = "ok"
        self.last_timings = {"reconstruction": time.perf_counter() - t0}
        return r

    # ---- persistence ------------------------------------------------------------------
    def _arrays(self) -> dict:
        a = self.mvm._arrays()
        a.update(og_probes=self.ranks.size, og_amplitude=self.amplitude, og_window=self.estimator.window,
                 og_smoothing=self.smoothing, og_cycles=self.estimator.cycles)
        return a

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "OGMVM":
        mvm = MVM._from_arrays(z, sensor, dm)
        return cls(mvm, probes=int(z["og_probes"]), amplitude=float(z["og_amplitude"]),
                   window=int(z["og_window"]), smoothing=float(z["og_smoothing"]),
                   cycles=[int(c) for c in z["og_cycles"]])

    def __repr__(self) -> str:
        return (f"OGMVM(probes={self.ranks.size}, amplitude={self.amplitude:g}, "
                f"window={self.estimator.window}, actuators={self.dm.actuators})")
