"""Unmodulated PCuReD with the row-global preprocessing against a noise-tuned MVM
(docs/spec.md 9.2, README "PCuReD, unmodulated: the row-global preprocessing").

``python docs/results/pcured_row_global.py N D [PHASES]`` prints a markdown table:
relative rms phase errors (median over PHASES = 10 test phases of 0.1 rad rms, von
Karman, L0 = 25 m, drawn by ``von_karman_phase`` with seeds 1000.., apart from the
training draws), noisy (Poisson, 1e4 photons per pupil pixel, seeded) and noise-free, for

* the MVM, full-frame and slopes signals, each tuned on the noisy frames over a
  regularisation grid 1e-3 .. 1 (the chosen value printed; an edge would be flagged),
* PCuReD with the local taps (calibrated, today's default),
* PCuReD row-global, widths w = 0, 1, 2 (each chord's differences from its own row, or
  also 1 or 2 rows either side, of sx and sy), operators fitted with photon-noise
  samples (the default) and without (``photons=None``).

The pyramid is the catalogue's (``masks.pyramid(N, N // 4)``), unmodulated, N x N grid
with a D-pixel disc pupil, a (D+1)^2 Fried mirror, float64.
"""

import sys
import time

import numpy as np

import fwfs_rt
from fwfs_rt.metrics import add_photon_noise, relative_rms_error
from fwfs_rt.sim.atmosphere import von_karman_phase

GRID = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0)


def main(N: int, D: int, count: int = 10) -> None:
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    truths = [von_karman_phase(N, D, rms=0.1, seed=1000 + s) * (pupil > 0) for s in range(count)]
    rng = np.random.default_rng(2)
    noisy = [add_photon_noise(sensor.intensity(t), 1e4, rng) for t in truths]
    clean = [sensor.intensity(t) for t in truths]

    def err(rec, frames):
        return float(np.median([relative_rms_error(rec.phase(f), t, pupil) for f, t in zip(frames, truths)]))

    rows = []
    mvm_noisy = None
    for signal in ("full-frame", "slopes"):
        t0 = time.perf_counter()
        m = fwfs_rt.MVM(sensor, dm, signal=signal, regularisation=GRID[0])
        scores = []
        for a in GRID:
            m.retune(a)
            scores.append(err(m, noisy))
        k = int(np.argmin(scores))
        m.retune(GRID[k])
        edge = " (grid edge)" if k in (0, len(GRID) - 1) else ""
        rows.append((f"MVM {signal}, a = {GRID[k]:g}{edge}", scores[k], err(m, clean), "-",
                     time.perf_counter() - t0))
        if signal == "full-frame":
            mvm_noisy = scores[k]
    t0 = time.perf_counter()
    pc = fwfs_rt.PCuReD(sensor, dm)
    rows.append(("PCuReD, local taps (calibrated, 9 taps)", err(pc, noisy), err(pc, clean), "-",
                 time.perf_counter() - t0))
    for w in (0, 1, 2):
        for photons, label in ((1e4, "noise samples"), (None, "noise-free fit")):
            t0 = time.perf_counter()
            rg = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", row_width=w, photons=photons)
            rows.append((f"PCuReD row-global, w = {w}, {label}", err(rg, noisy), err(rg, clean),
                         str(rg._core.row_operator_size), time.perf_counter() - t0))
    print(f"## Unmodulated pyramid, N = {N}, D = {D}, {dm.actuators} actuators, "
          f"{count} phases of 0.1 rad (median relative rms error)\n")
    print("| reconstructor | noisy (1e4 photons / pixel) | / MVM full-frame | noise-free | row MACs | calibration [s] |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, e_n, e_c, macs, secs in rows:
        print(f"| {name} | {e_n:.4f} | {e_n / mvm_noisy:.2f} | {e_c:.4f} | {macs} | {secs:.0f} |")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        raise SystemExit(__doc__)
    main(*(int(a) for a in sys.argv[1:]))
