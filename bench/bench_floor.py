"""How steady is the FFT floor between runs? The spread of core / floor over repeated runs.

Both the core's plan and FFTW's floor plan are chosen by timing in each run, so a ratio
near 1 moves between runs. Each run here is a fresh process (nothing planned before it,
no wisdom carried over) that plans the core's float32 N x N transform (``_core.FftF32``,
measuring planner) and three floors of the same size:

* ``one``: one FFTW_MEASURE planning (the floor before ``fwfs_rt.latency.best_floor``),
* ``best-of-K``: the fastest of K independent MEASURE plannings (``best_floor``; each
  forgets FFTW's wisdom first),
* ``patient``: one FFTW_PATIENT planning (FFTW's wider search),

then times the core's forward transform and each floor's in alternating blocks of 10
calls (the machine is shared: they see the same load) and prints the ratios of medians.
The parent prints, per floor, the median and the spread (max - min) of core / floor
over the runs, and the floor's own time relative to the fastest floor of its run.
Run::

    .venv/bin/python bench/bench_floor.py [--runs 6] [--calls 400] [--n 160] [--plannings 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np


def one_run(n: int, calls: int, plannings: int) -> dict:
    from fwfs_rt import _core
    from fwfs_rt.latency import best_floor

    core = _core.FftF32(n)
    t0 = time.perf_counter()
    floors = {"one": _core.FftwBestF32(n, "measure", fresh=True)}
    plan_s = {"one": time.perf_counter() - t0}
    t0 = time.perf_counter()
    floors[f"best-of-{plannings}"] = best_floor(n, "float32", plannings)
    plan_s[f"best-of-{plannings}"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    floors["patient"] = _core.FftwBestF32(n, "patient", fresh=True)
    plan_s["patient"] = time.perf_counter() - t0
    subjects = {"core": lambda c: core.time_calls(c, 1, 0)}
    subjects.update({k: (lambda c, f=f: f.time_calls(c, 1, 0)) for k, f in floors.items()})
    out = {k: [] for k in subjects}
    for _ in range(max(1, calls // 10)):
        for k, f in subjects.items():
            out[k].append(np.asarray(f(10)))
    med = {k: float(np.median(np.concatenate(v))) for k, v in out.items()}
    return {"ratio": {k: med["core"] / med[k] for k in floors}, "floor_us": {k: med[k] / 1e3 for k in floors},
            "core_us": med["core"] / 1e3, "plan_s": plan_s,
            "plans": {k: f.description for k, f in floors.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--calls", type=int, default=400, help="timed calls per subject and run")
    ap.add_argument("--n", type=int, default=160)
    ap.add_argument("--plannings", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(one_run(args.n, args.calls, args.plannings)))
        return 0
    runs = []
    for r in range(args.runs):
        print(f"run {r + 1} / {args.runs} ...", file=sys.stderr, flush=True)
        res = subprocess.run([sys.executable, __file__, "--child", "--n", str(args.n), "--calls", str(args.calls),
                              "--plannings", str(args.plannings)], capture_output=True, text=True, check=True)
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    kinds = list(runs[0]["ratio"])
    print(f"## core forward / floor, float32 N = {args.n}, {args.runs} runs (fresh processes), "
          f"{args.calls} calls each\n")
    print("| floor | core / floor: median | min - max | spread | floor / fastest floor of its run (median) "
          "| planning [s] (median) |")
    print("|---|---:|---:|---:|---:|---:|")
    for k in kinds:
        r = np.array([x["ratio"][k] for x in runs])
        rel = np.array([x["floor_us"][k] / min(x["floor_us"].values()) for x in runs])
        ps = np.median([x["plan_s"][k] for x in runs])
        print(f"| {k} | {np.median(r):.3f} | {r.min():.3f} - {r.max():.3f} | {r.max() - r.min():.3f} | "
              f"{np.median(rel):.3f} | {ps:.1f} |")
    print("\nper run (core / floor):")
    for x in runs:
        print("  " + ", ".join(f"{k} {x['ratio'][k]:.3f}" for k in kinds) + f"; core {x['core_us']:.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
