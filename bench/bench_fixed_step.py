"""The fixed step's convergence cost: NOPE with a calibrated fixed step (4 transforms an
iteration: no derivative) against the steepest-descent step (6 transforms), at the ELT
scale (N = 160, D = 74 pixels, float32, 4-sided pyramid), from a flat start.

The fixed step omega is calibrated on training frames: the omega of a log grid that
gives the lowest mean residual ||s - I(psi_3)|| after 3 iterations. On test frames (other
phase screens) it reports, per frame, the iterations the fixed step needs to reach the
residual of 3 steepest-descent iterations (capped at --cap), the residuals after 3
iterations of each, the phase errors against the truth (rms over the pupil, piston
removed), and the time of one iteration of each rule, measured interleaved
(``_core.time_calls``, (t(3) - t(1)) / 2). The break-even: the fixed step is cheaper per
unit of convergence only when it needs fewer than 6/4 = 1.5x the iterations.

Run::

    .venv/bin/python bench/bench_fixed_step.py [--rms 0.5 1.0] [--frames 8] [--cap 12]
"""

from __future__ import annotations

import argparse

import numpy as np

import fwfs_rt
from fwfs_rt.sim.atmosphere import von_karman_phase

N, D = 160, 74


def phase_error(a, b, pupil):
    d = (a - b)[pupil > 0]
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rms", type=float, nargs="+", default=[0.5, 1.0], help="phase rms over the pupil [rad]")
    ap.add_argument("--frames", type=int, default=8, help="training frames and test frames (each)")
    ap.add_argument("--cap", type=int, default=12, help="most fixed-step iterations tried")
    ap.add_argument("--calls", type=int, default=200, help="timed calls per rule")
    args = ap.parse_args(argv)
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float32")
    grid = np.geomspace(0.02, 2.0, 25)
    print(f"## NOPE's fixed step against steepest descent, N = {N}, D = {D}, float32, from flat\n")
    for rms in args.rms:
        def frames(seed0):
            out = []
            for s in range(args.frames):
                phi = von_karman_phase(N, D, telescope_diameter=39.0, r0=0.5, rms=rms, seed=seed0 + s) * pupil
                out.append((phi, np.asarray(sensor.intensity(phi), np.float32)))
            return out
        train, test = frames(1000), frames(2000)
        sd3 = fwfs_rt.Nope(sensor, iterations=3)
        # calibration: the omega of the grid with the lowest mean residual after 3 iterations
        mean_res = []
        for om in grid:
            fx = fwfs_rt.Nope(sensor, iterations=3, step=float(om))
            mean_res.append(np.mean([fx.reconstruct(f).residual_norms[-1] for _, f in train]))
        om = float(grid[int(np.argmin(mean_res))])
        fixed = {k: fwfs_rt.Nope(sensor, iterations=k, step=om) for k in range(1, args.cap + 1)}
        need, r_sd, r_fx, e_sd, e_fx = [], [], [], [], []
        for phi, f in test:
            a = sd3.reconstruct(f)
            target = a.residual_norms[-1]
            r_sd.append(target / np.linalg.norm(f))
            e_sd.append(phase_error(a.phase, phi, pupil))
            b = fixed[3].reconstruct(f)
            r_fx.append(b.residual_norms[-1] / np.linalg.norm(f))
            e_fx.append(phase_error(b.phase, phi, pupil))
            k_need = next((k for k in range(1, args.cap + 1)
                           if fixed[k].reconstruct(f).residual_norms[-1] <= target), None)
            need.append(k_need if k_need is not None else np.inf)
        frame = test[0][1]
        t = {}
        for name, rule in (("steepest", "steepest"), ("fixed", om)):
            n1 = fwfs_rt.Nope(sensor, iterations=1, step=rule)
            n3 = fwfs_rt.Nope(sensor, iterations=3, step=rule)
            a1, a3 = [], []
            for _ in range(max(1, args.calls // 10)):
                a1.append(np.asarray(n1._core.time_calls(frame, 10)))
                a3.append(np.asarray(n3._core.time_calls(frame, 10)))
            t[name] = (np.median(np.concatenate(a3)) - np.median(np.concatenate(a1))) / 2 / 1e3
        need = np.asarray(need, float)
        print(f"### phase rms {rms} rad (von Karman, {args.frames} training + {args.frames} test screens)\n")
        print(f"- calibrated fixed step omega = {om:.3g} (grid {grid[0]:.2g} - {grid[-1]:.2g}, 25 points)")
        print(f"- fixed-step iterations to the residual of 3 steepest-descent iterations, per test frame: "
              f"{', '.join('>' + str(args.cap) if not np.isfinite(k) else str(int(k)) for k in need)} "
              f"(median {np.median(need):.0f})")
        print(f"- relative residual after 3 iterations: steepest {np.median(r_sd):.3g}, fixed {np.median(r_fx):.3g} (medians)")
        print(f"- phase error after 3 iterations [rad rms]: steepest {np.median(e_sd):.3g}, fixed {np.median(e_fx):.3g} "
              f"(medians; the truth's rms {rms})")
        print(f"- one iteration: steepest {t['steepest']:.0f} us, fixed {t['fixed']:.0f} us "
              f"(ratio {t['fixed'] / t['steepest']:.2f}; 4/6 = 0.67 by transforms)")
        cost = np.median(need) * t["fixed"] / (3 * t["steepest"])
        print(f"- time to the steepest-descent residual, fixed / steepest: {cost:.2f} (median iterations)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
