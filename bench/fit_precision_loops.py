"""Does a float32 commands fit cost Strehl? Paired closed loops (the same seeds, screens
and noise draws) run with the pipeline's fit in double, in float32 and in float32 with one
step of iterative refinement in double (``Pipeline(fit_precision=...)``); prints, per
configuration, the paired mean Strehl difference against double with its standard error
(the spread of the per-seed differences / sqrt(seeds)), and writes every loop to a JSON.

    python bench/fit_precision_loops.py [--seeds 24] [--first-seed 1] [--sizes 8 16]
        [--cases BAND:R0:ITERATIONS ...] [--workers 2] [--out FILE]

One process per worker, one thread each (the loops are independent)."""

import argparse
import json
import multiprocessing as mp
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

PRECISIONS = ("double", "float", "float-refined")
BANDS = {"R": 0.7e-6, "K": 2.2e-6}
# (band, r0 [m], NOPE iterations): the paper's hard case and two easier ones; the
# iterations are those of the e2e test's configuration (quick_config: K 3, R 10)
CASES = (("R", 0.097, 10), ("R", 0.157, 10), ("K", 0.157, 3))
# telescope per size: subapertures -> (diameter [m], truth oversampling)
TELESCOPES = {8: (4.0, 4), 16: (8.0, 4), 32: (16.0, 2)}

_SYSTEMS = {}


def _system(n):
    from fwfs_rt.sim.loop import LoopSystem, Telescope

    if n not in _SYSTEMS:
        d, os_ = TELESCOPES[n]
        _SYSTEMS[n] = LoopSystem(Telescope(diameter=d, subapertures=n, os=os_))
    return _SYSTEMS[n]


def run_task(task):
    from fwfs_rt.sim.loop import closed_loop

    n, band, r0, iterations, seed, kind, steps, settle, gain = task
    system = _system(n)
    atm = system.atmosphere(r0, seed=seed)
    out = {}
    t = time.perf_counter()
    for prec in PRECISIONS:
        rec = system.reconstructor(kind, iterations=iterations, calibration="model", fit_precision=prec)
        res = closed_loop(system, rec, atmosphere=atm.copy(), steps=steps, settle=settle, seed=seed,
                          sensing=BANDS[band], gain=gain)
        out[prec] = float(res.strehl)
    return dict(n=n, band=band, r0=r0, iterations=iterations, seed=seed, reconstructor=kind, steps=steps,
                gain=gain, strehl=out, seconds=time.perf_counter() - t)


def summary(rows):
    groups = {}
    for r in rows:
        groups.setdefault((r["n"], r["band"], r["r0"], r["reconstructor"]), []).append(r)
    lines = ["| n | band | r0 [m] | seed | loops | Strehl double | float - double (+- SE) | "
             "refined - double (+- SE) | max abs(float - double) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups):
        g = groups[key]
        d = np.array([r["strehl"]["double"] for r in g])
        f = np.array([r["strehl"]["float"] for r in g]) - d
        q = np.array([r["strehl"]["float-refined"] for r in g]) - d
        se = lambda x: x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {len(g)} | {d.mean():.3f} | "
                     f"{f.mean():+.4f} +- {se(f):.4f} | {q.mean():+.5f} +- {se(q):.5f} | {np.abs(f).max():.3f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16], choices=sorted(TELESCOPES))
    ap.add_argument("--reconstructors", nargs="+", default=["mvm+nope", "pcured+nope"])
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--settle", type=int, default=40)
    ap.add_argument("--gain", type=float, default=0.4)
    ap.add_argument("--cases", nargs="+", metavar="BAND:R0:ITERATIONS",
                    help="the cases (default: R:0.097:10 R:0.157:10 K:0.157:3)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="fit_precision_loops.json")
    a = ap.parse_args(argv)
    cases = CASES if not a.cases else [(c.split(":")[0], float(c.split(":")[1]), int(c.split(":")[2]))
                                       for c in a.cases]
    tasks = [(n, band, r0, it, s, kind, a.steps, a.settle, a.gain)
             for n in a.sizes for band, r0, it in cases for kind in a.reconstructors
             for s in range(a.first_seed, a.first_seed + a.seeds)]
    t = time.perf_counter()
    rows = []
    with mp.get_context("fork").Pool(a.workers) as pool:
        for r in pool.imap_unordered(run_task, tasks):
            rows.append(r)
    print(summary(rows))
    print(f"{len(rows)} x {len(PRECISIONS)} loops in {time.perf_counter() - t:.0f} s")
    with open(a.out, "w") as fh:
        json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
