"""A closed AO loop (SPEC section 6), first version: frozen-flow atmosphere, the truth
sensor on a finer grid, a reconstructor on the detector-sampled model, a Fried mirror,
an integrator with a 2-frame delay at 1 kHz, and the science metrics.

Units: the mirror and the atmosphere are kept as optical path [m], so that sensing and
science wavelengths differ freely: the residual phase at a wavelength lambda is
``2 pi / lambda (opd_atmosphere - opd_mirror)``. The reconstructor returns commands in
[rad at the sensing wavelength] (the phase of the detector-sampled mirror); they become
path by ``lambda_s / (2 pi)`` and drive the same Fried geometry on the fine grid.

Control law (integrator, gain g, leak l, delay of 2 frames):
``c_{t+1} = (1 - l) c_t + g r_t`` with ``r_t`` the reconstruction of frame t, applied to
the mirror two frames later. Science: short-exposure PSFs ``|F(chi e^{i phi})|^2`` of the
residual at the science wavelength (zero-padded by 2), summed after a settling period;
long-exposure Strehl = peak of the mean PSF / peak of the diffraction-limited one, beside
the Marechal estimate ``exp(-sigma^2)`` of the mean residual variance.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from .. import masks as masks_mod
from .._checks import integer, real_number
from ..metrics import piston_free
from ..mirror import FriedDM
from ..pupil import disc_pupil
from ..reconstructors import MVM
from ..sensor import Sensor
from .atmosphere import FrozenFlowAtmosphere, Layer
from .truth import TruthSensor

__all__ = ["LoopResult", "closed_loop"]


@dataclass
class LoopResult:
    parameters: dict                   # the run's arguments
    strehl: float                      # long-exposure Strehl at the science wavelength
    marechal: float                    # exp(-mean residual variance) at the science wavelength
    residual_rms: np.ndarray           # per step [rad at the science wavelength]
    open_loop_rms: np.ndarray          # per step, the atmosphere alone [rad]
    short_strehl: np.ndarray           # per step
    seconds: dict = field(default_factory=dict)   # time per step of each part [s]
    long_psf: np.ndarray | None = None            # mean PSF / diffraction-limited peak
    residual_map: np.ndarray | None = None        # last residual phase [rad, science], pupil

    def to_json(self) -> dict:
        return {"parameters": self.parameters, "strehl": self.strehl, "marechal": self.marechal,
                "residual_rms_rad": self.residual_rms.tolist(),
                "open_loop_rms_rad": self.open_loop_rms.tolist(),
                "short_exposure_strehl": self.short_strehl.tolist(),
                "seconds_per_step": self.seconds}


def closed_loop(diameter: float = 8.0, subapertures: int = 16, os: int = 4, r0: float = 0.15,
                L0: float = 25.0, layers=None, sensing: float = 2.2e-6, science: float = 2.2e-6,
                gain: float = 0.4, leak: float = 0.0, steps: int = 200, settle: int = 50,
                photons: float | None = 1e4, read_noise: float = 1.0, background: float = 0.000321,
                regularisation: float = 1e-2, seed: int = 0, progress: bool = False,
                reconstructor: str = "mvm") -> LoopResult:
    """One closed loop of a 4-sided pyramid with an MVM or PCuReD (`reconstructor`), on a
    scaled telescope (the paper's ~0.5 m pitch by default: 8 m, 16 x 16 sensing pixels, a
    17 x 17 mirror)."""
    params = {k: v for k, v in locals().items() if k not in ("progress",)}
    params["layers"] = [vars(la) if hasattr(la, "__dict__") else la.__repr__() for la in (layers or [])]
    if reconstructor not in ("mvm", "pcured"):
        raise ValueError(f"reconstructor: expected 'mvm' or 'pcured', got {reconstructor!r} "
                         f"(the NOPE combinations are not in the loop yet)")
    n = integer("subapertures", subapertures, minimum=4)
    os = integer("os", os, minimum=1)
    steps = integer("steps", steps, minimum=1)
    settle = integer("settle", settle, minimum=0, maximum=steps - 1)
    gain = real_number("gain", gain, minimum=0.0)
    N = 2 * n                                  # detector: separated pupil images need N >= 2 D
    pupil = disc_pupil(N, n)
    make = lambda NN, DD: masks_mod.pyramid(NN, NN // 4)   # noqa: E731
    model = Sensor(pupil, make(N, n), dtype="float64")
    dm_model = FriedDM(n, pupil)
    if reconstructor == "mvm":
        recon = MVM(model, dm_model, regularisation=regularisation)
    else:
        from ..reconstructors import PCuReD

        recon = PCuReD(model, dm_model)
    truth = TruthSensor(make, N, n, os=os, photons=photons, read_noise=read_noise,
                        background=background, seed=seed)
    fine_pupil = truth.fine_pupil
    dm_fine = FriedDM(n, fine_pupil, active=dm_model.active)   # the same actuators
    scale = diameter / (os * n)                # [m / fine pixel]
    atm = FrozenFlowAtmosphere(os * N, scale, r0, L0, layers=layers or [Layer(1.0, 10.0, 0.0)],
                               seed=seed)
    on = fine_pupil > 0
    # science PSFs on a 2x zero-padded grid
    pad = 2 * os * N
    def psf(phase):
        field_ = np.zeros((pad, pad), complex)
        field_[:os * N, :os * N] = fine_pupil * np.exp(1j * phase)
        return np.abs(np.fft.fft2(field_)) ** 2
    peak0 = psf(np.zeros((os * N, os * N))).max()
    commands = np.zeros(dm_model.actuators)
    pipeline = [np.zeros_like(commands), np.zeros_like(commands)]   # 2-frame delay
    long_psf = np.zeros((pad, pad))
    res_rms, open_rms, short = [], [], []
    var_sum, var_n = 0.0, 0
    t_parts = {"atmosphere": 0.0, "truth sensor": 0.0, "reconstruction": 0.0, "mirror": 0.0,
               "science": 0.0}
    to_path = sensing / (2 * np.pi)
    for t in range(steps):
        t0 = time.perf_counter()
        atm.step()
        opd_atm = atm.phase(500e-9) * 500e-9 / (2 * np.pi)
        t1 = time.perf_counter()
        applied = pipeline.pop(0)
        opd_dm = dm_fine.phase(applied) * to_path
        residual_opd = opd_atm - opd_dm
        t2 = time.perf_counter()
        frame = truth.frame(2 * np.pi / sensing * residual_opd)
        t3 = time.perf_counter()
        commands = (1 - leak) * commands + gain * recon.reconstruct(frame).astype(np.float64)
        pipeline.append(commands.copy())
        t4 = time.perf_counter()
        phi_sci = 2 * np.pi / science * residual_opd
        r = piston_free(phi_sci, on)
        res_rms.append(float(np.sqrt(np.mean(r ** 2))))
        open_rms.append(float(np.sqrt(np.mean(piston_free(2 * np.pi / science * opd_atm, on) ** 2))))
        p = psf(phi_sci * on)
        short.append(float(p.max() / peak0))
        if t >= settle:
            long_psf += p
            var_sum += float(np.mean(r ** 2))
            var_n += 1
        t5 = time.perf_counter()
        for k, dt in zip(t_parts, (t1 - t0, t3 - t2, t4 - t3, t2 - t1, t5 - t4)):
            t_parts[k] += dt
        if progress and (t + 1) % max(1, steps // 10) == 0:
            print(f"step {t + 1}/{steps}: residual {res_rms[-1]:.3f} rad, short-exposure Strehl "
                  f"{short[-1]:.3f}", file=sys.stderr)
    long_psf /= max(1, steps - settle)
    return LoopResult(parameters=params, strehl=float(long_psf.max() / peak0),
                      marechal=float(np.exp(-var_sum / max(1, var_n))),
                      residual_rms=np.array(res_rms), open_loop_rms=np.array(open_rms),
                      short_strehl=np.array(short),
                      seconds={k: v / steps for k, v in t_parts.items()},
                      long_psf=np.fft.fftshift(long_psf) / peak0,
                      residual_map=np.where(on, phi_sci - phi_sci[on].mean(), np.nan))
