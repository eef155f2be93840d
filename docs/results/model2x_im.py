"""Interaction-matrix mismatch of NOPE's forward models against the instrument (docs/spec.md
section 4.11): ``python docs/results/model2x_im.py`` prints, for the detector-sampled
model, the 2x phase-grid model (``fine2``) and the truth's own oversampling (``fine``),
the relative Frobenius difference of the push-pull interaction matrix (+-0.01 rad per
actuator, each frame normalised by its sum, as in section 4.10) from the truth sensor's,
and, per mode of the truth's SVD, the range and median of the model's sensitivity over
the truth's (||IM_model v_i|| / s_i)."""

import numpy as np

from fwfs_rt.reconstructors import OversampledNope
from fwfs_rt.sim.loop import FINE2_M, LoopSystem, Telescope


def interaction(frame, actuators, amplitude=0.01):
    """The push-pull interaction matrix (pixels x actuators) of `frame` (commands ->
    detector frame), each frame normalised by its sum."""
    cols = []
    for a in range(actuators):
        c = np.zeros(actuators)
        c[a] = amplitude
        p, m = frame(c), frame(-c)
        cols.append((p / p.sum() - m / m.sum()).ravel() / (2 * amplitude))
    return np.array(cols).T


def main() -> None:
    system = LoopSystem(Telescope())
    na = system.dm.actuators
    mvm = system.linear("mvm", 3e-2)
    models = {
        "detector": lambda c: system.model.intensity(system.dm.phase(c)),
        f"fine2 (m = {FINE2_M}, float32)": OversampledNope(mvm, system.masks, m=FINE2_M, dtype="float32").model_frame,
        f"fine2 (m = {FINE2_M}, float64)": OversampledNope(mvm, system.masks, m=FINE2_M).model_frame,
        f"fine (m = {system.telescope.os})": OversampledNope(mvm, system.masks, m=system.telescope.os).model_frame,
    }
    truth = interaction(system.instrument_frame, na)
    _, s, vt = np.linalg.svd(truth, full_matrices=False)
    print(f"N = {system.telescope.N}, D = {system.telescope.subapertures}, {na} actuators, push-pull +-0.01 rad")
    print("| model | IM mismatch (Frobenius) | per-mode sensitivity model / truth: min - max (median) |")
    print("|---|---|---|")
    for name, frame in models.items():
        im = interaction(frame, na)
        ratio = np.linalg.norm(im @ vt.T, axis=0) / s
        print(f"| {name} | {np.linalg.norm(im - truth) / np.linalg.norm(truth):.1%} | "
              f"{ratio.min():.2f} - {ratio.max():.2f} ({np.median(ratio):.2f}) |")


if __name__ == "__main__":
    main()
