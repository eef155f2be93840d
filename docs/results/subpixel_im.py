"""Sub-pixel phase models on the detector grid against the instrument (issue 14; docs/spec.md
section 4.12): ``python docs/results/subpixel_im.py`` prints, for each candidate model
whose transforms stay at the detector model's size but which sees the mirror's phase at
the 2 x 2 fine points of every detector pixel, the interaction-matrix mismatch to the
truth sensor's (push-pull +-0.01 rad, flux-normalised, as docs/results/model2x_im.py) and
the frame mismatch ``||I_model - I_truth|| / ||I_truth||`` on held-out smooth mirror
shapes at 0.3 / 1 / 2 rad pupil rms (median of 10; model units, no refit), next to the
detector model and fine2 measured the same way.

The candidates (NumPy prototypes; ``u_ab = chi_ab exp(-i phi_ab)`` the field at the fine
point (a, b) of each detector pixel, offset ``delta_ab`` in {-1/4, +1/4}^2 pixel from its
centre; ``M_c``, ``w_c`` the detector grid's masks):

- ``avg``: the pixel average of the complex field, ``chi_eff = (1/4) sum_ab u_ab``, through
  the detector model's optics (one forward transform).
- ``poly-in``: the baseband spectrum of the fine field, exact on the detector's focal
  grid: ``U(k) = (1/4) sum_ab exp(-2 pi i k.delta_ab / N) F(u_ab)(k)`` (four forward
  transforms), the image sampled at the pixel centres.
- ``poly-in-out``: as ``poly-in``, the image also sampled at the four fine points and
  averaged (``I = (1/4) sum_ab sum_c w_c |F^-1(exp(+2 pi i k.delta_ab/N) M_c U)|^2``).
- ``avg-out``: ``avg``'s field, the image averaged over the four fine points.
"""

from __future__ import annotations

import numpy as np

from fwfs_rt.calibrated import _smooth_shapes
from fwfs_rt.mirror import FriedDM
from fwfs_rt.pupil import disc_pupil
from fwfs_rt.reconstructors import OversampledNope
from fwfs_rt.sim.loop import FINE2_M, LoopSystem, Telescope
from model2x_im import interaction     # the same push-pull matrix (this script's directory is on sys.path)

OFFSETS = ((-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25))   # (dy, dx) of fine point (a, b)


class SubpixelPrototype:
    """The detector-grid optics fed the mirror's phase at the 2 x 2 fine points of each
    detector pixel (module docstring); `kind` one of avg, poly-in, poly-in-out, avg-out."""

    def __init__(self, system: LoopSystem, kind: str):
        self.kind = kind
        N, D = system.telescope.N, system.telescope.subapertures
        self.N = N
        ms = system.model.mask_set
        self.masks = [np.fft.ifftshift(m) for m in ms.masks]
        self.weights = np.asarray(ms.weights, dtype=float)
        self.chi2 = disc_pupil(2 * N, 2 * D)
        self.dm2 = FriedDM(D, self.chi2, active=system.dm.active)
        k = np.fft.fftfreq(N) * N
        ky, kx = np.meshgrid(k, k, indexing="ij")
        self.ramps = [np.exp(-2j * np.pi * (ky * dy + kx * dx) / N) for dy, dx in OFFSETS]

    def fine_fields(self, commands):
        u = self.chi2 * np.exp(-1j * self.dm2.phase(commands))
        return [u[a::2, b::2] for a in (0, 1) for b in (0, 1)]

    def frame(self, commands) -> np.ndarray:
        parts = self.fine_fields(commands)
        if self.kind in ("avg", "avg-out"):
            U = np.fft.fft2(sum(parts) / 4)
        else:
            U = sum(r * np.fft.fft2(p) for r, p in zip(self.ramps, parts)) / 4
        out = np.zeros((self.N, self.N))
        for w, M in zip(self.weights, self.masks):
            if self.kind in ("avg", "poly-in"):
                out += w * np.abs(np.fft.ifft2(M * U)) ** 2
            else:
                for r in self.ramps:
                    out += w * np.abs(np.fft.ifft2(np.conj(r) * M * U)) ** 2 / 4
        return out


def main() -> None:
    system = LoopSystem(Telescope())
    na = system.dm.actuators
    mvm = system.linear("mvm", 3e-2)
    models = {"detector": lambda c: system.model.intensity(system.dm.phase(c))}
    for kind in ("avg", "poly-in", "poly-in-out", "avg-out"):
        models[kind] = SubpixelPrototype(system, kind).frame
    models[f"fine2 (m = {FINE2_M}, float64)"] = OversampledNope(mvm, system.masks, m=FINE2_M).model_frame
    truth = interaction(system.instrument_frame, na)
    _, s, vt = np.linalg.svd(truth, full_matrices=False)
    shapes = _smooth_shapes(system.dm, 10, np.random.default_rng(7))
    truth_frames = {a: [system.instrument_frame(a * c) for c in shapes] for a in (0.3, 1.0, 2.0)}
    print(f"N = {system.telescope.N}, D = {system.telescope.subapertures}, {na} actuators, push-pull +-0.01 rad")
    print("| model | IM mismatch (Frobenius) | per-mode sensitivity model / truth: min - max (median) "
          "| flat frame | frames 0.3 / 1 / 2 rad rms |")
    print("|---|---|---|---|---|")
    flat = system.instrument_frame(np.zeros(na))
    for name, frame in models.items():
        im = interaction(frame, na)
        ratio = np.linalg.norm(im @ vt.T, axis=0) / s
        err = []
        for a, tf in truth_frames.items():
            err.append(np.median([np.linalg.norm(frame(a * c) - t) / np.linalg.norm(t) for c, t in zip(shapes, tf)]))
        f0 = np.linalg.norm(frame(np.zeros(na)) - flat) / np.linalg.norm(flat)
        print(f"| {name} | {np.linalg.norm(im - truth) / np.linalg.norm(truth):.1%} | "
              f"{ratio.min():.2f} - {ratio.max():.2f} ({np.median(ratio):.2f}) | {f0:.1%} | "
              + " / ".join(f"{e:.1%}" for e in err) + " |", flush=True)


if __name__ == "__main__":
    main()
