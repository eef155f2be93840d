"""A calibrated real-time sensor model: the detector-grid operator with its transfer
function and pupil amplitude fitted to frames measured on the instrument (docs/spec.md
section 4.10).

The detector model ``I(phi) = |F^-1(M . F(chi e^{-i phi}))|^2`` (one channel) differs from
the optics it stands for: its pupil is a binary disc on the detector grid, its focal
field wraps around after ``N`` pixels, and a detector pixel integrates the intensity
over its area. :func:`fit_model` keeps the operator's form, and so its real-time cost,
and fits its parameters to what an RTC has, frames ``measure(commands)`` of the real
sensor through the real mirror:

- ``T``, the sampled transfer function on the ``N x N`` grid (complex, FFT order),
  started from the mask ``M``;
- ``chi``, the pupil amplitude on the detector pupil's pixels (real, grey at the edge),
  started from the disc.

Calibration data (all through the loop's mirror, commands in [rad] of mirror phase):
the flat frame, push-pull frames of every actuator at small and moderate amplitudes
(the interaction matrix's data), and push-pull frames of smooth random mirror shapes of
1-2 rad rms (the non-linear range that NOPE works in). The fit minimises the sum of
squared differences of the frames by L-BFGS (scipy) with the exact gradient:
with ``U = F(chi E)``, ``E = e^{-i phi}``, ``A = F^-1(T . U)``, ``I = |A|^2`` and
``Q = dL/dI`` per frame, ``B = Q A``,

    dL/dRe T + i dL/dIm T = 2 F(B) conj(U) / N^2
    dL/dchi               = 2 Re(conj(F^-1(conj(T) . F(B))) E)

summed over the frames (F = numpy's fft2, F^-1 its ifft2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._checks import integer, real_number
from .masks import MaskSet
from .mirror import FriedDM
from .sensor import Sensor

__all__ = ["CalibratedModel", "calibration_commands", "fit_model", "model_frames"]


def _smooth_shapes(dm: FriedDM, count: int, rng: np.random.Generator, slope: float = 11 / 3) -> np.ndarray:
    """`count` random mirror command vectors with a power-law spatial spectrum over the
    actuator grid (exponent `slope`, Kolmogorov-like), each normalised to unit rms phase
    over the pupil."""
    n1 = dm.n + 1
    ky, kx = np.meshgrid(np.fft.fftfreq(n1), np.fft.fftfreq(n1), indexing="ij")
    k = np.hypot(kx, ky)
    k[0, 0] = np.inf
    amp = k ** (-slope / 2)
    act = dm.active.ravel()
    pupil = dm.pupil > 0
    out = np.empty((count, dm.actuators))
    for i in range(count):
        w = np.fft.ifft2(amp * (rng.normal(size=(n1, n1)) + 1j * rng.normal(size=(n1, n1)))).real
        c = w.ravel()[act]
        ph = dm.phase(c)[pupil]
        ph = ph - ph.mean()
        out[i] = c / np.sqrt(np.mean(ph ** 2))
    return out


def calibration_commands(dm: FriedDM, amplitudes=(0.1, 0.5), shapes: int = 48,
                         shape_rms=(1.0, 2.0), seed: int = 0) -> np.ndarray:
    """The command vectors of the calibration (rows; [rad of mirror phase]): zero (the
    flat frame); every actuator pushed and pulled at each of `amplitudes`; `shapes`
    smooth random mirror shapes pushed and pulled at each pupil rms of `shape_rms`."""
    na = dm.actuators
    rows = [np.zeros((1, na))]
    for a in amplitudes:
        a = real_number("amplitudes", a, minimum=0.0, strict_minimum=True)
        eye = np.eye(na) * a
        rows += [eye, -eye]
    shapes = integer("shapes", shapes, minimum=0)
    if shapes:
        base = _smooth_shapes(dm, shapes, np.random.default_rng(integer("seed", seed, minimum=0)))
        for r in shape_rms:
            r = real_number("shape_rms", r, minimum=0.0, strict_minimum=True)
            rows += [base * r, -base * r]
    return np.concatenate(rows)


def model_frames(transfer_fft, chi, phases) -> np.ndarray:
    """Frames ``sum_c |F^-1(T_c . F(chi e^{-i phi}))|^2`` of the detector-grid model for
    phases (P, N, N) [rad]; `transfer_fft` (n_c, N, N) or (N, N), FFT order."""
    T = np.asarray(transfer_fft)
    T = T[None] if T.ndim == 2 else T
    U = np.fft.fft2(chi * np.exp(-1j * np.asarray(phases)))
    return sum(np.abs(np.fft.ifft2(Tc * U)) ** 2 for Tc in T)


def subpixel_start(mask_fft, channels: int) -> np.ndarray:
    """The fit's start for `channels` channels: the mask times the phase ramps that shift
    the detector sampling by sub-pixel offsets ``delta_c`` (a pixel integrates the
    intensity over its area, which a sum over sampling offsets approximates), each
    channel weighted ``1/channels``. Offsets: 1 channel (0, 0); 2: (+-1/4, +-1/4) on the
    diagonal; 4: the 2 x 2 grid of (+-1/4, +-1/4) [pixels]."""
    offsets = {1: [(0.0, 0.0)], 2: [(-0.25, -0.25), (0.25, 0.25)],
               4: [(dy, dx) for dy in (-0.25, 0.25) for dx in (-0.25, 0.25)]}
    if channels not in offsets:
        raise ValueError(f"channels: expected 1, 2 or 4, got {channels!r}")
    N = mask_fft.shape[0]
    k = np.fft.fftfreq(N)
    ky, kx = np.meshgrid(k, k, indexing="ij")
    return np.stack([mask_fft * np.exp(2j * np.pi * (ky * dy + kx * dx)) / np.sqrt(channels)
                     for dy, dx in offsets[channels]])


@dataclass
class CalibratedModel:
    """The fitted model: `transfer` (complex (n_c, N, N), centred order: one mask per
    channel, weights 1) and `pupil` (real (N, N)); `sensor(dtype)` builds the
    :class:`fwfs_rt.Sensor`. report: the fit's figures (frames used, cost before/after,
    iterations)."""

    transfer: np.ndarray
    pupil: np.ndarray
    report: dict = field(default_factory=dict)

    @property
    def mask_set(self) -> MaskSet:
        T = np.asarray(self.transfer)
        T = T[None] if T.ndim == 2 else T
        return MaskSet(masks=tuple(T), weights=np.ones(len(T)), name="calibrated")

    def sensor(self, dtype="float64", threads: int = 1, planner: str = "estimate") -> Sensor:
        return Sensor(self.pupil, self.mask_set, dtype=dtype, threads=threads, planner=planner)


def fit_model(measure, sensor: Sensor, dm: FriedDM, commands=None, iterations: int = 150,
              fit_pupil: bool = True, channels: int = 1, signal_weight: float = 0.0) -> CalibratedModel:
    """Fit the transfer function and pupil amplitude of `sensor` (a one-channel detector
    model on the mirror `dm`'s grid: the start) to frames ``measure(c) -> (N, N)`` of the
    instrument for the rows of `commands` (default :func:`calibration_commands`).
    Only `measure` is called: the instrument's internals are never read. iterations:
    the L-BFGS limit. fit_pupil: fit chi too (else the transfer function alone).
    channels: transfer functions fitted (1, 2 or 4; :func:`subpixel_start`): the real-time
    cost per NOPE iteration grows as ``3 + 3 channels`` FFTs. signal_weight: the weight
    of a second term, the push-pull signals ``(I(c) - I(-c)) / 2|c|`` of every pair of
    opposite commands against the measured ones, relative to their energy (0: the frames
    alone, the default of the loops measured so far)."""
    from scipy.optimize import minimize

    if not isinstance(sensor, Sensor):
        raise ValueError(f"sensor: expected a fwfs_rt.Sensor, got {type(sensor).__name__}")
    if sensor.channels != 1:
        raise ValueError(f"sensor: expected a one-channel model (unmodulated), got {sensor.channels} channels")
    if not isinstance(dm, FriedDM) or dm.pupil.shape != (sensor.N, sensor.N):
        raise ValueError(f"dm: expected a fwfs_rt.FriedDM on the sensor's {sensor.N} x {sensor.N} grid")
    if not callable(measure):
        raise ValueError("measure: expected a function commands -> (N, N) frame")
    iterations = integer("iterations", iterations, minimum=1)
    N = sensor.N
    C = calibration_commands(dm) if commands is None else np.asarray(commands, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != dm.actuators or not np.all(np.isfinite(C)):
        raise ValueError(f"commands: expected a finite (P, {dm.actuators}) array")
    data = np.empty((len(C), N, N))
    for i, c in enumerate(C):
        f = np.asarray(measure(c.copy()), dtype=np.float64)
        if f.shape != (N, N) or not np.all(np.isfinite(f)):
            raise ValueError(f"measure: expected a finite ({N}, {N}) frame, got {f.shape}")
        data[i] = f
    phases = np.stack([dm.phase(c) for c in C])
    E = np.exp(-1j * phases)
    support = sensor.pupil > 0
    ns = int(support.sum())
    T0 = subpixel_start(np.fft.ifftshift(sensor.mask_set.masks[0]) * np.sqrt(sensor.mask_set.weights[0]),
                        channels)
    nc, NN = channels, N * N
    chi0 = sensor.pupil.astype(np.float64)
    scale = 1.0 / np.sum(data ** 2)        # the cost relative to the frames' energy
    signal_weight = real_number("signal_weight", signal_weight, minimum=0.0)
    # pairs of opposite commands (push, pull) and their 1 / (2 |c|): the signals' term
    key = {C[i].tobytes(): i for i in range(len(C))}
    plus, minus, inv = [], [], []
    for i in range(len(C)):
        j = key.get((-C[i]).tobytes())
        amp = np.max(np.abs(C[i]))
        if j is not None and j > i and amp > 0:
            plus.append(i), minus.append(j), inv.append(1.0 / (2 * amp))
    plus, minus = np.array(plus, int), np.array(minus, int)
    inv = np.array(inv)[:, None, None]
    signals = (data[plus] - data[minus]) * inv
    scale_s = signal_weight / np.sum(signals ** 2) if signal_weight > 0 and len(plus) else 0.0

    def unpack(x):
        T = (x[:nc * NN] + 1j * x[nc * NN:2 * nc * NN]).reshape(nc, N, N)
        chi = chi0.copy()
        if fit_pupil:
            chi[support] = x[2 * nc * NN:]
        return T, chi

    def cost(x):
        T, chi = unpack(x)
        U = np.fft.fft2(chi * E)
        A = [np.fft.ifft2(Tc * U) for Tc in T]
        R = sum(np.abs(Ac) ** 2 for Ac in A) - data
        L = 0.5 * scale * np.sum(R ** 2)
        Q = scale * R                                          # dL/dI
        if scale_s:
            I = R + data
            D = (I[plus] - I[minus]) * inv - signals
            L += 0.5 * scale_s * np.sum(D ** 2)
            Q[plus] += scale_s * D * inv
            Q[minus] -= scale_s * D * inv
        gT, Y = np.empty((nc, N, N), complex), 0.0
        for c in range(nc):
            FB = np.fft.fft2(Q * A[c])
            gT[c] = 2 * np.sum(FB * np.conj(U), axis=0) / NN
            if fit_pupil:
                Y = Y + np.fft.ifft2(np.conj(T[c]) * FB)
        g = [gT.real.ravel(), gT.imag.ravel()]
        if fit_pupil:
            g.append(2 * np.sum((np.conj(Y) * E).real, axis=0)[support])
        return L, np.concatenate(g)

    x0 = np.concatenate([T0.real.ravel(), T0.imag.ravel()] + ([chi0[support]] if fit_pupil else []))
    L0, _ = cost(x0)
    res = minimize(cost, x0, jac=True, method="L-BFGS-B", options=dict(maxiter=iterations, maxcor=20, gtol=1e-14, ftol=1e-15))
    T, chi = unpack(res.x)
    report = dict(frames=len(C), channels=nc, signal_weight=signal_weight, pairs=len(plus), cost_start=float(2 * L0), cost_end=float(2 * res.fun),
                  iterations=int(res.nit), message=str(res.message), support=ns)
    return CalibratedModel(transfer=np.fft.fftshift(T, axes=(1, 2)), pupil=chi, report=report)
