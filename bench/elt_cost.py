"""The cost of the experiment at the paper's scale (``fwfs-rt e2e --elt``: 37 m, 74 x 74,
a 75 x 75 mirror, 160^2 detector, truth oversampled 5 times on an 800^2 grid), measured
piece by piece on this machine and extrapolated to the full table.

    python bench/elt_cost.py [--repeats 3] [--json OUT.json] [--no-atmosphere] [--screens fft|infinite]

Measured (medians of `repeats`, one thread, as a sweep's work unit runs):

- one loop step's simulator parts: the frozen-flow atmosphere's step and phase (3
  layers, 800^2), the mirror's phase on the fine grid, the truth frame (800^2 sensor,
  binned), the science PSF (the pupil's box zero-padded);
- the reconstructors' per-frame work: the full-frame MVM's matrix-vector product
  (actuators x N^2, float32, a random matrix of the calibrated one's shape), one NOPE
  iteration on the 160^2 model (the real-time pipeline's cost grows by one such per
  iteration), and the commands fit's sparse solve;
- the calibration: one truth frame of a push-pull (the instrument calibration takes two
  per actuator) and the MVM's regularised inverse, extrapolated from a timed
  ``(n x n) @ (n x N^2)`` product at n = 1000 by its n^2 N^2 flops. It is made once per
  configuration (``run_e2e`` with a calibration cache: the push-pull split over the
  workers, an inverse per regularisation), not once per worker process.
- the atmosphere: by default the FFT screens with subharmonics (``screens="fft"``, what
  ``--elt`` uses), built for the longest loop; ``--screens infinite`` measures aotools'
  infinite screens instead (which did not finish building in 15 minutes here).

The table's cost then follows from the counts of the default experiment (its tuning
grids without expansions, the table's loops) with `steps` per loop; printed and written
to JSON. Nothing here is a hard-coded time: every figure is this run's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def note(what, value) -> None:
    """Print a measurement as it comes (the atmosphere's construction alone takes minutes)."""
    print(f"{what}: {value}", flush=True)


def median_time(fn, repeats: int) -> float:
    fn()                                        # the first call plans / warms up
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return statistics.median(t)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-atmosphere", dest="atmosphere", action="store_false",
                    help="skip the frozen-flow atmosphere (its 3 aotools screens of 1138^2 take many "
                         "minutes to build on a loaded machine); the step's total then lacks it")
    ap.add_argument("--screens", choices=("fft", "infinite"), default="fft",
                    help="the atmosphere's screens (default: %(default)s, as --elt runs)")
    args = ap.parse_args(argv)
    from fwfs_rt.nope import Nope
    from fwfs_rt.reconstructors.nope import laplacian_prior
    from fwfs_rt.sim.e2e import E2EConfig
    from fwfs_rt.sim.loop import LoopSystem, Telescope

    tel = Telescope.elt()
    out = {"telescope": dict(diameter=tel.diameter, subapertures=tel.subapertures, os=tel.os, N=tel.N)}
    t0 = time.perf_counter()
    system = LoopSystem(tel)
    out["system_build_s"] = time.perf_counter() - t0
    note("system build [s]", out["system_build_s"])
    n_act = system.dm.actuators
    rng = np.random.default_rng(0)
    c = 0.1 * rng.standard_normal(n_act)
    truth = system.truth
    truth.set_noise(1e4, 1.0, 0.000321, np.random.SeedSequence(1))
    fine = system.dm_fine.phase(c)
    step = {}
    step["mirror"] = median_time(lambda: system.dm_fine.phase(c), args.repeats)
    step["truth sensor"] = median_time(lambda: truth.frame(fine), args.repeats)
    step["science"] = median_time(lambda: system.psf(fine), args.repeats)
    note("simulator step parts [s]", step)
    N = tel.N
    R = rng.standard_normal((n_act, N * N), dtype=np.float32)
    f = rng.standard_normal(N * N, dtype=np.float32)
    rec = {"mvm matvec": median_time(lambda: R @ f, args.repeats)}
    del R
    nope = Nope(system.model, iterations=1)
    frame = system.model.intensity(system.dm.phase(c))
    rec["nope iteration"] = median_time(lambda: nope.reconstruct(nope.normalise(frame)), args.repeats)
    import scipy.sparse as sp
    from scipy.sparse.linalg import factorized

    H = system.dm.influence_matrix()
    HtH = (H.T @ H).tocsc()
    LtL, mu = laplacian_prior(system.dm, float(HtH.diagonal().sum()), 0.1)
    solve = factorized((HtH + mu * LtL + 1e-6 * HtH.diagonal().mean() * sp.identity(n_act, format="csc")).tocsc())
    rhs = H.T @ rng.standard_normal(H.shape[0])
    rec["commands fit"] = median_time(lambda: solve(rhs), args.repeats)
    note("reconstruction parts [s]", rec)
    A = rng.standard_normal((1000, 1000))
    B = rng.standard_normal((1000, N * N // 4))
    t_mm = median_time(lambda: A @ B, 1)
    flops_rate = 2 * 1000 * 1000 * (N * N // 4) / t_mm
    cal = {"truth frame": median_time(lambda: truth.clean_frame(fine), args.repeats)}
    cal["instrument push-pull (2 frames per actuator)"] = 2 * n_act * cal["truth frame"]
    cal["mvm inverse (n^2 N^2 flops)"] = 2 * n_act ** 2 * N * N / flops_rate + 2 * n_act ** 3 / flops_rate
    note("calibration [s]", cal)
    if args.atmosphere:
        t0 = time.perf_counter()
        duration = max(E2EConfig().steps, E2EConfig().tuning_steps) * 1e-3
        atm = system.atmosphere(0.139, seed=1, screens=args.screens,
                                duration=duration if args.screens == "fft" else None)
        out["atmosphere_build_s"] = time.perf_counter() - t0
        note("atmosphere build [s]", out["atmosphere_build_s"])
        step["atmosphere"] = median_time(lambda: (atm.step(), atm.phase(500e-9)), args.repeats)
        note("atmosphere step [s]", step["atmosphere"])
    sim = sum(step.values())
    cfg = E2EConfig()
    # loops of the default experiment (no grid expansion): tuning and table
    bands = len(cfg.bands)
    linear_tuning = bands * (len(cfg.gains) * len(cfg.regularisations) * (2 + 1)   # mvm, mvm (model), mvm-og
                             + len(cfg.gains))                                      # pcured
    nope_tuning = bands * 2 * len(cfg.gains) * len(cfg.priors)
    per_r0 = bands * 2 * len(cfg.r0s) * len(cfg.r0_gains)
    table = bands * len(cfg.r0s) * len(cfg.seeds) * (len(cfg.reconstructors) + 1 + 2)
    its = cfg.iterations
    recon_step = {"linear": rec["mvm matvec"],
                  "nope K": rec["mvm matvec"] + its["K"] * rec["nope iteration"] + rec["commands fit"],
                  "nope R": rec["mvm matvec"] + its["R"] * rec["nope iteration"] + rec["commands fit"]}
    step_s = {k: sim + v for k, v in recon_step.items()}
    mean_step = (step_s["linear"] * 3 + (step_s["nope K"] + step_s["nope R"]))/ 5
    loops = {"tuning": linear_tuning + nope_tuning + per_r0, "table": table}
    cpu_s = {"tuning": loops["tuning"] * cfg.tuning_steps * mean_step,
             "table": loops["table"] * cfg.steps * mean_step,
             # once per configuration (the cache), split over the workers: the instrument's
             # push-pull, an inverse per (calibration, regularisation) of the MVMs
             "calibration (once)": cal["instrument push-pull (2 frames per actuator)"]
             + cal["mvm inverse (n^2 N^2 flops)"] * 2 * len(cfg.regularisations)}
    out["screens"] = args.screens if args.atmosphere else None
    out.update(simulator_step_s=step, reconstruction_s=rec, calibration_s=cal, step_s=step_s,
               loops=loops, cpu_s=cpu_s, cpu_hours=sum(cpu_s.values()) / 3600,
               steps=dict(table=cfg.steps, tuning=cfg.tuning_steps))
    print(json.dumps(out, indent=1, default=float))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)
    return out


if __name__ == "__main__":
    main()
