"""Time per closed-loop step of each part for the default scaled telescope and
the --elt preset, in one run.

Parts: atmosphere (frozen-flow layers sampled on the fine grid), mirror (the fine-grid
mirror phase of the applied commands), truth sensor (fine-grid pyramid, binning, noise),
reconstruction (for NOPE: the seed, the iterations and the regularised fit, also shown
apart), science (residual, K-band PSF). Also the one-off set-up: calibration of the
reconstructors and the atmosphere's screens. Run::

    .venv/bin/python bench/bench_loop.py [--steps 200] [--elt-steps 20] [--no-elt]

The ELT preset (37 m, 74 x 74 sensing pixels, a 75 x 75 mirror, 800^2 fine grid) needs
~5 GB and a few minutes for its calibration (4300 actuators, full-frame MVM).
"""

from __future__ import annotations

import argparse
import time

from fwfs_rt.sim.loop import BANDS, DEFAULT_LAYERS, LoopSystem, Telescope, closed_loop

PARTS = ("atmosphere", "mirror", "truth sensor", "reconstruction", "science")


def run(label, telescope, cases, steps, layers, signal="full-frame"):
    t0 = time.perf_counter()
    system = LoopSystem(telescope, mvm_signal=signal)
    t_system = time.perf_counter() - t0
    t0 = time.perf_counter()
    atm = system.atmosphere(0.157, layers=layers, seed=1)
    t_atm = time.perf_counter() - t0
    print(f"\n{label}: {telescope.diameter:g} m, {telescope.subapertures} x {telescope.subapertures}, "
          f"detector {telescope.N}^2, fine grid {telescope.N * telescope.os}^2, {len(layers)} layer(s); "
          f"set-up {t_system:.1f} s, screens {t_atm:.1f} s; {steps} steps, r0 = 15.7 cm; "
          f"MVM signal {signal}")
    print("| reconstructor | band | calibration [s] | " + " | ".join(PARTS) + " | total [ms/step] | NOPE: seed, iterations, fit [ms] |")
    print("|---|---|---|" + "---|" * (len(PARTS) + 2))
    for kind, band, iterations in cases:
        t0 = time.perf_counter()
        recon = system.reconstructor(kind, iterations=iterations, prior=0.3)
        t_cal = time.perf_counter() - t0
        res = closed_loop(system, recon, atmosphere=atm.copy(), sensing=BANDS[band], gain=0.3,
                          steps=steps, settle=0, seed=1)
        ms = [res.seconds[p] * 1e3 for p in PARTS]
        nope = "-" if res.nope is None else ", ".join(
            f"{v * 1e3:.2f}" for v in res.nope["seconds_per_step"].values())
        name = kind if res.nope is None else f"{kind} ({iterations} it.)"
        if res.nope is not None and "fine" in kind:
            nope = nope + " (no fit)"
        print(f"| {name} | {band} | {t_cal:.1f} | " + " | ".join(f"{v:.2f}" for v in ms)
              + f" | {sum(ms):.2f} | {nope} |", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="steps per default-telescope loop")
    ap.add_argument("--elt-steps", type=int, default=20, help="steps per ELT loop")
    ap.add_argument("--no-elt", action="store_true", help="skip the ELT preset")
    args = ap.parse_args(argv)
    cases = [("mvm", "K", 0), ("pcured", "K", 0), ("mvm+nope", "K", 5), ("pcured+nope", "R", 20),
             ("mvm+nope-fine", "R", 20)]
    run("default", Telescope(), cases, args.steps, DEFAULT_LAYERS)
    if not args.no_elt:
        run("--elt", Telescope.elt(), [("mvm", "K", 0)], args.elt_steps, DEFAULT_LAYERS[:1])
        run("--elt", Telescope.elt(), [("mvm", "K", 0), ("mvm+nope", "K", 5)], args.elt_steps,
            DEFAULT_LAYERS[:1], signal="slopes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
